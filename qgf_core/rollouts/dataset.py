"""The LeRobotDataset (v3) of one recording session: feature spec, create / resume-append, read back.

Features follow docs/architecture.md: the cameras, `observation.state`, `action` (what was executed),
and per frame the sampler's normalized chunk (`chunk.actions`, zeros where no chunk was produced),
its flag `chunk.produced` (float32 0/1) and the guidance diagnostics `chunk.q_unguided` /
`chunk.q_guided` (NaN when unguided or no chunk).

lerobot 0.6.1 keeps one parquet writer open across episodes and writes the parquet footer and the
buffered episode metadata only in `finalize()`: a killed process would leave every episode of the
session unreadable. `RolloutWriter` therefore finalizes after every saved episode and reopens the
dataset with `LeRobotDataset.resume` for the next one (one parquet file per episode, which lerobot
reads as any other multi-file dataset), so a kill loses at most the episode in progress. lerobot's
reopen reads every episode's metadata file through `datasets` (and caches a new arrow copy of all of
them each time), which made each save O(episodes so far) in time and disk; `EpisodeMetadataCache`
gives it the same table from the files it already read plus the one new file. What a kill
in the middle of saving leaves behind is rolled back by `qgf_core.rollouts.recovery` on the next open;
the writer holds the recording lock that keeps other processes from "repairing" an episode it is
still writing, and keeps a backup of info.json as of the last complete episode.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import logging
import shutil
import sys
import weakref
from pathlib import Path
from typing import Any

import numpy as np

from qgf_core.errors import QGFError
from qgf_core.rollouts import layout

FPS = 15
CHUNK_SIZE = 50
CHUNK_KEYS = ("chunk.actions", "chunk.produced", "chunk.q_unguided", "chunk.q_guided")
CONTROL_STEP = "control_step"  # decision-frames datasets: the episode's control step (15 Hz) a stored frame was seen at
INFO_FILE = Path("meta") / "info.json"


def repo_id_for(root: Path) -> str:
    return f"local/{Path(root).name}"


def camera_feature(height: int, width: int, use_videos: bool) -> dict:
    return {
        "dtype": "video" if use_videos else "image",
        "shape": (height, width, 3),
        "names": ["height", "width", "channels"],
    }


def chunk_features(action_dim: int, chunk_size: int = CHUNK_SIZE) -> dict[str, dict]:
    """The qgf per-frame chunk features (the same on a simulator and on a robot)."""
    scalar = {"dtype": "float32", "shape": (1,), "names": None}
    return {
        "chunk.actions": {"dtype": "float32", "shape": (chunk_size, action_dim), "names": None},
        "chunk.produced": dict(scalar),
        "chunk.q_unguided": dict(scalar),
        "chunk.q_guided": dict(scalar),
    }


def rollout_features(
    cameras: dict[str, tuple[int, int]],
    state_names: list[str],
    action_names: list[str],
    *,
    use_videos: bool = False,
    chunk_size: int = CHUNK_SIZE,
    decision_frames: bool = False,
) -> dict[str, dict]:
    """Feature spec: `observation.images.<camera>` (H, W, 3), state, action, and the chunk features.

    decision_frames: the session stores only the frames where a chunk was produced; each then carries
    `control_step`, its step in the episode (lerobot numbers stored frames 0, 1, 2, ... itself).
    """
    features: dict[str, dict] = {}
    for name, (height, width) in cameras.items():
        features[f"observation.images.{name}"] = camera_feature(height, width, use_videos)
    features["observation.state"] = {"dtype": "float32", "shape": (len(state_names),), "names": list(state_names)}
    features["action"] = {"dtype": "float32", "shape": (len(action_names),), "names": list(action_names)}
    features.update(chunk_features(len(action_names), chunk_size))
    if decision_frames:
        features[CONTROL_STEP] = {"dtype": "int64", "shape": (1,), "names": None}
    return features


def rollout_frame(observation: dict[str, Any], action: np.ndarray, chunk: "Any | None", task: str,
                  control_step: int | None = None) -> dict:
    """One dataset frame from the policy-keyed observation, the executed action and the chunk (if produced).

    `chunk` is a `ChunkOutput` (or None on frames that executed an older chunk's actions);
    `control_step`: the frame's step in the episode, for sessions that store decision frames only.
    """
    action = np.asarray(action, dtype=np.float32)
    frame = {key: value for key, value in observation.items() if key.startswith("observation.images.")}
    frame["observation.state"] = np.asarray(observation["observation.state"], dtype=np.float32)
    frame["action"] = action
    nan = np.array([np.nan], dtype=np.float32)
    if chunk is None:
        frame["chunk.actions"] = None  # filled with zeros of the right shape by RolloutWriter
        frame["chunk.produced"] = np.zeros(1, dtype=np.float32)
        frame["chunk.q_unguided"] = nan
        frame["chunk.q_guided"] = nan.copy()
    else:
        diagnostics = chunk.diagnostics or {}
        frame["chunk.actions"] = np.asarray(chunk.chunk, dtype=np.float32)
        frame["chunk.produced"] = np.ones(1, dtype=np.float32)
        frame["chunk.q_unguided"] = _scalar(diagnostics.get("q_unguided"))
        frame["chunk.q_guided"] = _scalar(diagnostics.get("q_guided"))
    if control_step is not None:
        frame[CONTROL_STEP] = np.array([control_step], dtype=np.int64)
    frame["task"] = task
    return frame


def _scalar(value: Any) -> np.ndarray:
    """A diagnostic (float, 0-d/1-element array or tensor, or an ensemble's (K,) values) as a (1,) float32."""
    if value is None:
        return np.array([np.nan], dtype=np.float32)
    arr = np.asarray(value.detach().cpu() if hasattr(value, "detach") else value, dtype=np.float64).reshape(-1)
    if arr.size == 0:
        return np.array([np.nan], dtype=np.float32)
    return np.array([arr.mean()], dtype=np.float32)  # an ensemble's members are averaged


def read_info(root: Path) -> dict:
    """meta/info.json of a LeRobotDataset (cheap: no lerobot import)."""
    path = Path(root) / INFO_FILE
    if not Path(root).exists():
        raise QGFError(f"Dataset directory {root} does not exist; record one with `qgf record`.")
    if not path.exists():
        raise QGFError(f"{root} is not a LeRobotDataset (no {INFO_FILE}); pass a directory written by `qgf record`.")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise QGFError(f"{path} is not valid JSON ({exc.msg}); the dataset is damaged.") from None


def episode_lengths(root: Path) -> list[int]:
    """Frames per episode, from the dataset's episode metadata (pyarrow only, no lerobot import)."""
    import pyarrow.parquet as pq

    info = read_info(root)
    lengths: dict[int, int] = {}
    for path in sorted((Path(root) / "meta" / "episodes").glob("chunk-*/file-*.parquet")):
        try:
            table = pq.read_table(path, columns=["episode_index", "length"]).to_pydict()
        except Exception as exc:  # noqa: BLE001 - pyarrow raises several types for a torn file
            raise QGFError(f"{path} cannot be read ({str(exc).splitlines()[0]}): a recording was interrupted while "
                           f"saving an episode; `qgf label {root} --repair` rolls it back to the last complete one.") from None
        for idx, length in zip(table["episode_index"], table["length"], strict=True):
            lengths[int(idx)] = int(length)
    total = int(info.get("total_episodes", len(lengths)))
    return [lengths.get(i, 0) for i in range(total)]


def check_same_features(root: Path, existing: dict, wanted: dict) -> None:
    """Refuse to append frames whose features differ from the dataset's (names, shapes, dtypes)."""
    for key, spec in wanted.items():
        have = existing.get(key)
        if have is None:
            raise QGFError(f"{root} has no feature {key!r}; it was recorded with other cameras or without chunks, record into a new --name.")
        if tuple(have["shape"]) != tuple(spec["shape"]) or have["dtype"] != spec["dtype"]:
            raise QGFError(
                f"{root}: feature {key!r} is {have['dtype']} {tuple(have['shape'])} but this run records "
                f"{spec['dtype']} {tuple(spec['shape'])}; use the same --image-size / cameras or a new --name."
            )
    extra = [k for k in existing if k not in wanted and not _is_default_feature(k)]
    if extra:
        raise QGFError(f"{root} has features {extra} this run would not record; record into a new --name.")


class _ImageWriteErrors(logging.Handler):
    """lerobot's `write_image` logs a failed camera-image write and carries on (the episode then fails
    later, at save, with a PIL traceback about a truncated PNG); this keeps those messages so the
    writer can stop at the first one with a sentence."""

    def __init__(self):
        super().__init__(logging.ERROR)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


IMAGE_WRITER_LOGGER = "lerobot.datasets.image_writer"
_NO_SPACE_WORDS = ("No space left", "Disk quota exceeded", "File too large", "[Errno 28]", "[Errno 122]", "[Errno 27]")


def _disk_full(root: Path, margin: int = 64 * 1024) -> bool:
    try:
        return shutil.disk_usage(root).free < margin
    except OSError:
        return False


class EpisodeMetadataCache:
    """lerobot's `load_episodes(root)` for a session this process is appending to, read incrementally.

    The writer adds one `meta/episodes` parquet file per saved episode; each file read before is kept
    (keyed by its size and mtime, so a file rewritten by a rollback is read again). The result equals
    lerobot's own (same rows, columns and features, `stats/*` left out as lerobot leaves them out);
    anything unexpected falls back to lerobot's loader.
    """

    def __init__(self) -> None:
        self._tables: dict[Path, tuple[tuple[int, int], Any]] = {}

    def __call__(self, root: Path):
        import datasets
        import pyarrow as pa
        import pyarrow.parquet as pq
        from lerobot.datasets.io_utils import load_episodes
        from lerobot.datasets.utils import EPISODES_DIR

        try:
            paths = sorted((Path(root) / EPISODES_DIR).glob("*/*.parquet"))
            tables = []
            for path in paths:
                stat = path.stat()
                key = (stat.st_size, stat.st_mtime_ns)
                cached = self._tables.get(path)
                if cached is None or cached[0] != key:
                    names = [n for n in pq.read_schema(path).names if not n.startswith("stats/")]
                    cached = self._tables[path] = (key, pq.read_table(path, columns=names))
                tables.append(cached[1])
            for gone in set(self._tables) - set(paths):
                del self._tables[gone]
            names = tables[0].schema.names
            # datasets would otherwise fingerprint the table by pickling all of it: O(episodes) again.
            fingerprint = hashlib.sha256(repr([(str(p), self._tables[p][0]) for p in paths]).encode()).hexdigest()[:16]
            return datasets.Dataset(pa.concat_tables([table.select(names) for table in tables]), fingerprint=fingerprint)
        except Exception:  # noqa: BLE001 - an odd layout is lerobot's to read (and to explain)
            self._tables.clear()
            return load_episodes(root)


def _let_go(root: Path, handler: logging.Handler) -> None:
    from qgf_core.rollouts.recovery import release_lock

    release_lock(root)
    logging.getLogger(IMAGE_WRITER_LOGGER).removeHandler(handler)


def _is_default_feature(key: str) -> bool:
    return key in ("timestamp", "frame_index", "episode_index", "index", "task_index")


class RolloutWriter:
    """Appends whole episodes to a LeRobotDataset; every saved episode is finalized on disk at once.

    Usage: `add_frame(...)` for each frame, then `save_episode()` (or `discard_episode()`).
    """

    def __init__(self, root: Path, features: dict[str, dict], *, fps: int = FPS, robot_type: str | None = None, resume: bool = False):
        import datasets
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        from qgf_core.rollouts import recovery

        datasets.disable_progress_bars()  # one "Map" bar per saved episode would bury the recording's own bar
        self.root = Path(root)
        layout.check_dataset_path(self.root)
        self.repo_id = repo_id_for(self.root)
        self.features = features
        self._dataset: LeRobotDataset | None = None
        self._episode_metadata = EpisodeMetadataCache()
        self._zeros_chunk = np.zeros(features["chunk.actions"]["shape"], dtype=np.float32)
        self._image_errors = _ImageWriteErrors()
        logging.getLogger(IMAGE_WRITER_LOGGER).addHandler(self._image_errors)
        # The recording lock (taken below, or already by `qgf record`) goes when the writer does, so a
        # process that recorded in-process (tests, notebooks) does not keep the directory locked.
        weakref.finalize(self, _let_go, self.root, self._image_errors)
        use_videos = any(spec["dtype"] == "video" for spec in features.values())
        if resume:
            report = recovery.recover_recording(self.root, keep_lock=True)
            if report.busy:
                raise QGFError(f"Another process is recording into {self.root} right now; wait for it to finish, or record into another --name/--out.")
            for line in report.lines():  # `qgf record` has normally done this already (then there is nothing left)
                print(line, file=sys.stderr)
            info = read_info(self.root)
            if int(info.get("fps", fps)) != fps:
                raise QGFError(f"{self.root} was recorded at {info.get('fps')} fps, this run records at {fps}; use a new --name.")
            check_same_features(self.root, info["features"], features)
            self.features = {k: v for k, v in info["features"].items() if not _is_default_feature(k)}
            self._remove_unsaved_frames()
        else:
            if self.root.exists() and any(self.root.iterdir()):
                raise QGFError(f"{self.root} already exists and is not empty; pass --resume to append to it or choose another --name/--out.")
            if self.root.exists():
                recovery.release_lock(self.root)
                self.root.rmdir()  # lerobot's create() wants to make the directory itself
            try:
                self._dataset = LeRobotDataset.create(
                    repo_id=self.repo_id, fps=fps, features=features, root=self.root,
                    robot_type=robot_type, use_videos=use_videos, video_backend="pyav",
                )
                recovery.acquire_lock(self.root)
                self._dataset.finalize()  # an empty, valid dataset on disk before the first episode
            except OSError as exc:
                if layout.is_no_space(exc):
                    raise layout.no_space_error(self.root, exc, "create the dataset") from None
                raise
            self._dataset = None
            self._backup_info()

    @property
    def num_episodes(self) -> int:
        return int(read_info(self.root)["total_episodes"])

    def _open(self):
        if self._dataset is None:
            from unittest import mock

            from lerobot.datasets import dataset_metadata
            from lerobot.datasets.lerobot_dataset import LeRobotDataset

            # Only for this call: lerobot's metadata reads the episodes through our cache.
            with mock.patch.object(dataset_metadata, "load_episodes", self._episode_metadata):
                self._dataset = LeRobotDataset.resume(self.repo_id, root=self.root, video_backend="pyav")
        return self._dataset

    def _remove_unsaved_frames(self) -> None:
        """Temporary per-frame images of an episode that a killed run never saved."""
        images = self.root / "images"
        if images.exists():
            shutil.rmtree(images)

    def add_frame(self, frame: dict) -> None:
        if frame.get("chunk.actions") is None:
            frame = {**frame, "chunk.actions": self._zeros_chunk}
        dataset = self._open()
        doing = f"record episode {dataset.meta.total_episodes}"
        try:
            dataset.add_frame(frame)  # writes each camera image to a temporary PNG
        except OSError as exc:
            if layout.is_no_space(exc):
                raise layout.no_space_error(self.root, exc, doing) from None
            raise
        if self._image_errors.messages:
            message = self._image_errors.messages[-1]
            self._image_errors.messages.clear()
            if any(word in message for word in _NO_SPACE_WORDS) or _disk_full(self.root):
                raise layout.no_space_error(self.root, OSError(errno.ENOSPC, "No space left on device"), doing) from None
            raise QGFError(f"lerobot could not write a camera image of this episode ({message}); every episode saved before is kept.")

    def save_episode(self) -> int:
        """Write the buffered episode and finalize the files; returns its episode index.

        A full disk while saving drops this episode (rolled back at once) and raises one sentence;
        every episode saved before stays readable.
        """
        import datasets

        from qgf_core.rollouts import recovery

        dataset = self._open()
        index = dataset.meta.total_episodes
        datasets.disable_progress_bars()  # lerobot turns them back on after each of its own calls
        try:
            dataset.save_episode()
            dataset.finalize()
        except OSError as exc:  # PIL's UnidentifiedImageError (a truncated frame) is an OSError too
            full = layout.is_no_space(exc) or _disk_full(self.root)
            if not full:
                raise
            if not layout.is_no_space(exc):
                exc = OSError(errno.ENOSPC, "No space left on device")
            self._abandon(dataset)
            with contextlib.suppress(Exception):  # the next open repairs whatever this could not
                recovery.recover_recording(self.root, keep_lock=True)
            raise layout.no_space_error(self.root, exc, f"save episode {index}") from None
        self._dataset = None
        self._backup_info()
        return index

    def _abandon(self, dataset) -> None:
        """Give up a dataset whose save failed: close what can be closed, and make sure lerobot's
        finalize-on-garbage-collection does not write this episode's metadata after the rollback."""
        import contextlib

        with contextlib.suppress(Exception):
            dataset.finalize()
        for part in (getattr(dataset, "writer", None), getattr(dataset, "meta", None)):
            if part is not None and hasattr(part, "_finalized"):
                part._finalized = True  # lerobot's own idempotence flag: its __del__ then does nothing
            buffer = getattr(part, "_metadata_buffer", None)
            if isinstance(buffer, list):
                buffer.clear()
        self._dataset = None
        self._remove_unsaved_frames()

    def _backup_info(self) -> None:
        """meta/info.json as of the last complete episode (lerobot rewrites info.json in place, so a kill
        at the wrong instant can leave it empty; recovery restores it from this copy)."""
        from qgf_core.files import write_json_atomic
        from qgf_core.rollouts.layout import INFO_BACKUP

        with contextlib.suppress(OSError):  # a backup that cannot be written only weakens a later repair
            write_json_atomic(self.root / INFO_BACKUP, json.loads((self.root / INFO_FILE).read_text()))

    def discard_episode(self) -> None:
        if self._dataset is not None:
            if self._dataset.has_pending_frames():
                self._dataset.clear_episode_buffer()
            self._dataset.finalize()
            self._dataset = None
        self._remove_unsaved_frames()

    def close(self) -> None:
        self.discard_episode()
        _let_go(self.root, self._image_errors)


def open_dataset(root: Path, **kwargs):
    """Read a recorded session with lerobot's own `LeRobotDataset` (offline, from `root`).

    A recording torn by a kill is rolled back to its last complete episode first (saying so on stderr),
    so lerobot always finds every file it needs on disk and never turns to the hub.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from qgf_core.rollouts.recovery import recover_recording

    read_info(root)
    for line in recover_recording(root).lines():
        print(line, file=sys.stderr)
    try:
        return LeRobotDataset(repo_id_for(root), root=root, video_backend="pyav", **kwargs)
    except (OSError, ValueError, KeyError) as exc:
        raise QGFError(f"lerobot could not read {root} ({exc.__class__.__name__}: {str(exc).splitlines()[0] if str(exc) else ''}); "
                       f"`qgf label {root} --list` shows what is wrong.") from None
