"""The HDF5 chunk store: create it atomically, open it with the schema check, read it back.

Layout and attributes are the contract in docs/architecture.md ("The chunk store"). Frames are
stored once (images gzip uint8, one frame per HDF5 chunk) and chunk examples point at them by row,
so an observation and the next observation never hold the same image twice. Only h5py and numpy
are imported here.
"""

from __future__ import annotations

import contextlib
import json
import os
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from qgf_core.chunks.schema import SCHEMA_NAME, SCHEMA_VERSION, TRAIN, VAL, check_schema, read_json_attr
from qgf_core.errors import QGFError, SchemaMismatch
from qgf_core.files import publish, remove_stale_temps, temp_beside

IMAGE_GZIP_LEVEL = 4  # h5py's default level; per-frame chunks keep random access to one frame cheap
SPLIT_NAMES = {TRAIN: "train", VAL: "validation"}


def _import_h5py():
    import h5py

    return h5py


def _open_h5(path: Path, mode: str):
    """h5py.File, with a missing or non-HDF5 file turned into one sentence."""
    h5py = _import_h5py()
    path = Path(path)
    if not path.exists():
        raise QGFError(f"Chunk store {path} does not exist; create it with `qgf align`.")
    try:
        return h5py.File(path, mode)
    except OSError as exc:
        if "unable to lock file" in str(exc).lower():  # HDF5 file locking: another process has it open for writing
            raise QGFError(f"{path} is open in another process (qgf extract, train or align?); wait for it to finish and retry.") from None
        raise SchemaMismatch(
            f"{path} is not a readable HDF5 file ({exc.__class__.__name__}: {str(exc).splitlines()[0]}); "
            "it is corrupt or not a chunk store, re-create it with `qgf align`."
        ) from None


@dataclass
class StoreSummary:
    """The paper's Table I for one chunk store."""

    path: str  # the file summarized
    episodes: int  # episodes aligned
    successes: int  # of which succeeded
    failures: int  # of which failed (timeouts included)
    timeouts: int  # of the failures, those that ran out of time
    chunks: int  # aligned chunk examples
    frames: int  # stored observation frames
    train_episodes: int  # episodes in the training split
    val_episodes: int  # episodes in the validation split
    train_chunks: int  # chunks in the training split
    val_chunks: int  # chunks in the validation split
    train_positive: int  # chunks with reward 1 in the training split
    val_positive: int  # chunks with reward 1 in the validation split
    chunk_source: str  # "sampler", "rebuilt-from-actions" or "mixed"
    policy: dict  # identity of the policy whose statistics normalized the data
    tokens_done: int  # frames with visual tokens (0 before `qgf extract`)

    def table_rows(self) -> list[tuple[str, str]]:
        """(item, value) rows in the order of the paper's Table I."""
        plural = "" if self.timeouts == 1 else "s"
        fails = f"{self.failures:,}" + (f", {self.timeouts:,} timeout{plural}" if self.timeouts else "")
        return [
            ("Episodes (success/failure)", f"{self.episodes:,} ({self.successes:,}/{fails})"),
            ("Aligned chunks", f"{self.chunks:,}"),
            ("Train/validation episodes", f"{self.train_episodes:,}/{self.val_episodes:,}"),
            ("Train/validation chunks", f"{self.train_chunks:,}/{self.val_chunks:,}"),
            ("Positive-reward chunks", f"{self.train_positive:,}/{self.val_positive:,}"),
            ("Chunk source", self.chunk_source),
            ("Visual tokens", f"{self.tokens_done:,}/{self.frames:,} frames"),
        ]


class ChunkStore:
    """An open, schema-checked chunk store. Use `open_store(path)`; close with `.close()` or `with`."""

    def __init__(self, f, path: Path):
        self.f = f
        self.path = Path(path)

    def __enter__(self) -> "ChunkStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.f.close()

    # --- metadata -------------------------------------------------------------------------
    @property
    def policy(self) -> dict:
        """Identity of the policy whose statistics normalized states and chunks."""
        return read_json_attr(self.f, "policy", {}) or {}

    @property
    def cameras(self) -> list[str]:
        return read_json_attr(self.f, "cameras", []) or []

    @property
    def chunk_source(self) -> str:
        return _str(self.f.attrs.get("chunk_source", ""))

    @property
    def num_frames(self) -> int:
        return int(self.f["frames/state"].shape[0])

    @property
    def num_chunks(self) -> int:
        return int(self.f["chunks/frame"].shape[0])

    @property
    def state_dim(self) -> int:
        return int(self.f.attrs["state_dim"])

    @property
    def action_dim(self) -> int:
        return int(self.f.attrs["action_dim"])

    @property
    def chunk_size(self) -> int:
        return int(self.f.attrs["chunk_size"])

    # --- tokens ---------------------------------------------------------------------------
    @property
    def has_tokens(self) -> bool:
        return "tokens" in self.f

    @property
    def tokens_policy(self) -> dict | None:
        return read_json_attr(self.f["tokens"], "policy") if self.has_tokens else None

    @property
    def token_form(self) -> str | None:
        return _str(self.f["tokens"].attrs.get("token_form")) if self.has_tokens else None

    @property
    def token_shape(self) -> tuple[int, int] | None:
        return tuple(self.f["tokens"].shape[1:]) if self.has_tokens else None

    def tokens_done(self) -> np.ndarray:
        """(F,) bool: frames whose visual tokens are stored."""
        if not self.has_tokens or "tokens_done" not in self.f:
            return np.zeros(self.num_frames, dtype=bool)
        return self.f["tokens_done"][:].astype(bool)

    def tokens(self, frames: np.ndarray) -> np.ndarray:
        """(len(frames), N, D) float16 tokens of these /frames rows (any order, repeats allowed)."""
        return _take_rows(self.f["tokens"], frames)

    def images(self, camera: str, frames: np.ndarray) -> np.ndarray:
        """(len(frames), H, W, 3) uint8 images of one camera for these /frames rows."""
        return _take_rows(self.f[f"frames/images/{camera}"], frames)

    # --- arrays for training (qgf_core.chunks.dataset) -------------------------------------
    def states(self) -> np.ndarray:
        """(F, state_dim) float32 normalized state of every stored frame."""
        return np.asarray(self.f["frames/state"][:], dtype=np.float32)

    def transitions(self, split: int) -> dict[str, np.ndarray]:
        """Per-chunk arrays of one split (TRAIN or VAL); states and tokens are per frame (`states`, `tokens`).

        Keys: chunk (row in /chunks), frame, next_frame (-1 when terminal), actions, reward, terminal, episode.
        """
        if split not in (TRAIN, VAL):
            raise ValueError(f"split must be TRAIN ({TRAIN}) or VAL ({VAL}), got {split!r}")
        c = self.f["chunks"]
        rows = np.flatnonzero(c["split"][:] == split)
        return {
            "chunk": rows,
            "frame": c["frame"][:][rows].astype(np.int64),
            "next_frame": c["next_frame"][:][rows].astype(np.int64),
            "actions": np.ascontiguousarray(_take_rows(c["actions"], rows), dtype=np.float32),
            "reward": c["reward"][:][rows].astype(np.float32),
            "terminal": c["terminal"][:][rows].astype(np.float32),
            "episode": c["episode"][:][rows].astype(np.int64),
        }

    def sessions(self) -> dict[str, dict]:
        """dataset name -> the recording session's provenance (condition, critic, beta; see align), {} for older stores."""
        return read_json_attr(self.f, "sessions", {}) or {}

    def episode_guided(self) -> np.ndarray:
        """(E,) bool: the episode was recorded by a guided (critic-steered) policy."""
        sessions = self.sessions()
        names = [_str(n) for n in self.f["episodes/dataset"][:]]
        return np.array([bool((sessions.get(n) or {}).get("critic")) for n in names], dtype=bool)

    def token_rows(self) -> dict[tuple[str, int, int], int]:
        """(dataset name, episode index, frame index) -> /frames row, for the frames that have visual tokens."""
        e = self.f["episodes"]
        names = [_str(n) for n in e["dataset"][:]]
        episode_index = e["episode_index"][:]
        episode, frame_index = self.f["frames/episode"][:], self.f["frames/frame_index"][:]
        return {(names[episode[r]], int(episode_index[episode[r]]), int(frame_index[r])): int(r)
                for r in np.flatnonzero(self.tokens_done())}

    def summary(self) -> StoreSummary:
        e = self.f["episodes"]
        c = self.f["chunks"]
        outcome = np.array([_str(o) for o in e["outcome"][:]])
        ep_split = e["split"][:]
        split = c["split"][:]
        reward = c["reward"][:]
        return StoreSummary(
            path=str(self.path),
            episodes=int(outcome.size),
            successes=int((outcome == "success").sum()),
            failures=int((outcome != "success").sum()),
            timeouts=int((outcome == "timeout").sum()),
            chunks=int(split.size),
            frames=self.num_frames,
            train_episodes=int((ep_split == TRAIN).sum()),
            val_episodes=int((ep_split == VAL).sum()),
            train_chunks=int((split == TRAIN).sum()),
            val_chunks=int((split == VAL).sum()),
            train_positive=int(((split == TRAIN) & (reward > 0)).sum()),
            val_positive=int(((split == VAL) & (reward > 0)).sum()),
            chunk_source=self.chunk_source,
            policy=self.policy,
            tokens_done=int(self.tokens_done().sum()),
        )


def open_store(path: str | os.PathLike, mode: str = "r") -> ChunkStore:
    """Open a chunk store ("r" or "r+") after checking its schema; one sentence if it is not one."""
    if mode not in ("r", "r+"):
        raise ValueError("open_store mode must be 'r' or 'r+' (create stores with StoreWriter)")
    path = Path(path)
    f = _open_h5(path, mode)
    try:
        check_schema(f, path)
        for key in ("frames/state", "chunks/frame", "chunks/next_frame", "chunks/actions", "episodes/split"):
            if key not in f:
                raise SchemaMismatch(f"{path} is missing /{key}; the file is incomplete or corrupt, re-run `qgf align`.")
    except BaseException:
        f.close()
        raise
    return ChunkStore(f, path)


class StoreWriter:
    """Writes a new chunk store into a temporary file beside `out`; `commit()` renames it into place.

    Frames and chunks are appended per episode (resizable datasets), so memory stays one episode.
    If anything fails before `commit()`, the temporary file is removed and `out` is untouched.
    """

    def __init__(self, out: Path, *, cameras: dict[str, tuple[int, int]], state_dim: int, action_dim: int, chunk_size: int):
        h5py = _import_h5py()
        self.out = Path(out)
        self.removed_temps = remove_stale_temps(self.out, in_use=_open_elsewhere)  # a killed run's leftovers
        self.tmp = temp_beside(self.out)
        self.f = h5py.File(self.tmp, "w")
        self.cameras = list(cameras)
        self.chunk_size = chunk_size
        self.episodes: list[dict] = []
        f = self.f
        fr = f.create_group("frames")
        images = fr.create_group("images")
        for cam, (h, w) in cameras.items():
            images.create_dataset(
                cam, shape=(0, h, w, 3), maxshape=(None, h, w, 3), dtype=np.uint8,
                chunks=(1, h, w, 3), compression="gzip", compression_opts=IMAGE_GZIP_LEVEL,
            )
        fr.create_dataset("state", shape=(0, state_dim), maxshape=(None, state_dim), dtype=np.float32, chunks=(1024, state_dim))
        for key in ("episode", "frame_index"):
            fr.create_dataset(key, shape=(0,), maxshape=(None,), dtype=np.int64, chunks=(4096,))
        ch = f.create_group("chunks")
        for key, dtype in (("frame", np.int64), ("next_frame", np.int64), ("episode", np.int64)):
            ch.create_dataset(key, shape=(0,), maxshape=(None,), dtype=dtype, chunks=(4096,))
        ch.create_dataset("actions", shape=(0, chunk_size, action_dim), maxshape=(None, chunk_size, action_dim),
                          dtype=np.float32, chunks=(64, chunk_size, action_dim), compression="gzip", compression_opts=1)
        ch.create_dataset("reward", shape=(0,), maxshape=(None,), dtype=np.float32, chunks=(4096,))
        ch.create_dataset("terminal", shape=(0,), maxshape=(None,), dtype=np.uint8, chunks=(4096,))
        ch.create_dataset("split", shape=(0,), maxshape=(None,), dtype=np.uint8, chunks=(4096,))
        f.create_group("episodes")
        f.attrs["state_dim"] = state_dim
        f.attrs["action_dim"] = action_dim
        f.attrs["chunk_size"] = chunk_size

    @property
    def num_frames(self) -> int:
        return int(self.f["frames/state"].shape[0])

    def add_episode(self, *, dataset: str, episode_index: int, outcome: str, split: int, chunk_source: str,
                    images: dict[str, np.ndarray], state: np.ndarray, frame_index: np.ndarray,
                    next_local: np.ndarray, actions: np.ndarray, reward: np.ndarray, terminal: np.ndarray) -> None:
        """Append one episode: its chunk frames (one per chunk, in order) and the chunks on them.

        `next_local` is the index of the next chunk inside this episode (-1 when terminal).
        """
        episode_row = len(self.episodes)
        n = int(state.shape[0])
        base = self.num_frames
        rows = np.arange(base, base + n, dtype=np.int64)
        nxt = np.where(next_local >= 0, base + next_local, -1).astype(np.int64)
        _append(self.f["frames/state"], state.astype(np.float32))
        _append(self.f["frames/episode"], np.full(n, episode_row, dtype=np.int64))
        _append(self.f["frames/frame_index"], frame_index.astype(np.int64))
        for cam in self.cameras:
            _append(self.f[f"frames/images/{cam}"], images[cam])
        ch = self.f["chunks"]
        _append(ch["frame"], rows)
        _append(ch["next_frame"], nxt)
        _append(ch["episode"], np.full(n, episode_row, dtype=np.int64))
        _append(ch["actions"], actions.astype(np.float32))
        _append(ch["reward"], reward.astype(np.float32))
        _append(ch["terminal"], terminal.astype(np.uint8))
        _append(ch["split"], np.full(n, split, dtype=np.uint8))
        self.episodes.append({"dataset": dataset, "episode_index": episode_index, "outcome": outcome,
                              "split": split, "chunk_source": chunk_source})

    def carry_tokens(self, old: ChunkStore, new_rows: np.ndarray, old_rows: np.ndarray, block: int = 256) -> int:
        """Copy the visual tokens of `old_rows` of a previous store into `new_rows` (increasing) of this one."""
        new_rows, old_rows = np.asarray(new_rows, np.int64), np.asarray(old_rows, np.int64)
        if new_rows.size == 0:
            return 0
        create_tokens(self.f, self.num_frames, old.token_shape, old.tokens_policy, old.token_form)
        tokens, done = self.f["tokens"], self.f["tokens_done"]
        for i in range(0, new_rows.size, block):
            dst, src = new_rows[i : i + block], old_rows[i : i + block]
            tokens[dst] = old.tokens(src)
            done[dst] = 1
        return int(new_rows.size)

    def commit(self, *, policy: dict, chunk_source: str, fps: int, split_seed: int, extra: dict | None = None) -> Path:
        """Write /episodes and the root attributes last, then rename the file into place."""
        from qgf_core import __version__

        h5py = _import_h5py()
        e = self.f["episodes"]
        text = h5py.string_dtype()
        eps = self.episodes
        e.create_dataset("dataset", data=np.array([x["dataset"] for x in eps], dtype=object), dtype=text)
        e.create_dataset("episode_index", data=np.array([x["episode_index"] for x in eps], dtype=np.int64))
        e.create_dataset("outcome", data=np.array([x["outcome"] for x in eps], dtype=object), dtype=text)
        e.create_dataset("split", data=np.array([x["split"] for x in eps], dtype=np.uint8))
        e.create_dataset("chunk_source", data=np.array([x["chunk_source"] for x in eps], dtype=object), dtype=text)
        a = self.f.attrs
        a["qgf_version"] = __version__
        a["policy"] = json.dumps(policy)
        a["chunk_source"] = chunk_source
        a["fps"] = int(fps)
        a["cameras"] = json.dumps(self.cameras)
        a["split_seed"] = int(split_seed)
        a["created_at"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
        for k, v in (extra or {}).items():
            a[k] = json.dumps(v)
        # The schema marks a finished file, so a half-written temp file is never mistaken for a store.
        a["schema"] = SCHEMA_NAME
        a["schema_version"] = SCHEMA_VERSION
        self.f.close()
        publish(self.tmp, self.out)
        return self.out

    def abort(self) -> None:
        with contextlib.suppress(Exception):
            self.f.close()
        with contextlib.suppress(FileNotFoundError):
            self.tmp.unlink()


def create_tokens(f, num_frames: int, token_shape: tuple[int, int], policy: dict, token_form: str) -> None:
    """/tokens (F, N, D) float16, allocated in full now (later batch writes change no HDF5 metadata), and /tokens_done."""
    h5py = _import_h5py()
    dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
    dcpl.set_alloc_time(h5py.h5d.ALLOC_TIME_EARLY)
    space = h5py.h5s.create_simple((num_frames, *token_shape))
    h5py.h5d.create(f.id, b"tokens", h5py.h5t.IEEE_F16LE, space, dcpl=dcpl)
    f.create_dataset("tokens_done", data=np.zeros(num_frames, dtype=np.uint8))
    f["tokens"].attrs["policy"] = json.dumps(policy)
    f["tokens"].attrs["token_form"] = token_form
    f.flush()


def _open_elsewhere(path: Path) -> bool:
    """True when another process holds this HDF5 file open for writing (HDF5's file lock refuses us)."""
    try:
        _import_h5py().File(path, "r").close()
    except OSError as exc:
        return "lock" in str(exc).lower()
    return False


def _append(ds, values: np.ndarray) -> None:
    n = ds.shape[0]
    ds.resize(n + values.shape[0], axis=0)
    ds[n:] = values


def _take_rows(ds, rows) -> np.ndarray:
    """ds[rows] for any integer rows (h5py needs increasing unique indices)."""
    rows = np.asarray(rows, dtype=np.int64)
    if rows.size == 0:
        return np.zeros((0, *ds.shape[1:]), dtype=ds.dtype)
    uniq, inverse = np.unique(rows, return_inverse=True)
    if uniq.size > 0.5 * ds.shape[0]:  # most rows wanted: one contiguous read is faster than fancy indexing
        return ds[int(uniq[0]) : int(uniq[-1]) + 1][uniq - uniq[0]][inverse]
    return ds[uniq][inverse]


def _str(value) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)
