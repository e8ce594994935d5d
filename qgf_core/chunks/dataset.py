"""Training view of the chunk store: one IQL transition (s, z, a, r, d, s', z') per chunk.

Everything is read through the store's one reader (`qgf_core.chunks.store.open_store`): the small
arrays (indices, actions, rewards, states) once into memory; the visual tokens (float16 on disk,
float32 out) on demand from one open store kept per process / DataLoader worker.
A DataLoader batch is read with one HDF5 selection (`__getitems__`), not one read per item.

`TransitionView` adds each chunk's Monte-Carlo return (`monte_carlo_returns`) and holds small token
sets in memory: the view that critic training and its quality measures read.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from qgf_core.chunks.schema import TOKEN_FORM, TRAIN, VAL
from qgf_core.chunks.store import ChunkStore, open_store
from qgf_core.errors import QGFError


@dataclass(frozen=True)
class ChunkStoreInfo:
    """What a critic must record about the chunk store it was trained on."""

    path: str
    policy: dict  # identity of the policy whose statistics normalized states/actions and made the tokens
    token_form: str
    token_shape: tuple[int, int]  # (N, D) visual tokens per frame
    state_dim: int
    action_dim: int
    chunk_size: int
    n_train: int
    n_val: int


def _info(store: ChunkStore) -> ChunkStoreInfo:
    """The store's metadata after checking that its tokens exist and match the policy that aligned it."""
    path = store.path
    if not store.has_tokens:
        raise QGFError(f"{path} has no visual tokens (/tokens); run `qgf extract {path}` before `qgf train`.")
    if store.token_form != TOKEN_FORM:
        raise QGFError(
            f"{path} holds tokens of form {store.token_form!r} but this qgf trains on {TOKEN_FORM!r}; re-run `qgf extract {path}`."
        )
    token_policy = store.tokens_policy or {}
    if store.policy.get("fingerprint") != token_policy.get("fingerprint"):
        raise QGFError(
            f"{path}: the tokens were extracted with policy {token_policy.get('name')!r} but the chunks were normalized "
            f"with policy {store.policy.get('name')!r}; re-run `qgf extract {path}` with the store's policy."
        )
    split = store.f["chunks/split"][:]
    actions = store.f["chunks/actions"]
    return ChunkStoreInfo(
        path=str(path), policy=store.policy, token_form=store.token_form,
        token_shape=tuple(int(v) for v in store.token_shape), state_dim=int(store.f["frames/state"].shape[1]),
        action_dim=int(actions.shape[2]), chunk_size=int(actions.shape[1]),
        n_train=int((split == TRAIN).sum()), n_val=int((split == VAL).sum()),
    )


def store_info(path: str | os.PathLike) -> ChunkStoreInfo:
    """Read and check the store's metadata (schema, tokens present and consistent) without loading data."""
    with open_store(path) as store:
        return _info(store)


class ChunkDataset(torch.utils.data.Dataset):
    """IQL transitions of one split: dict(state, tokens, actions, reward, terminal, next_state, next_tokens).

    A terminal chunk has no next observation; its own observation stands in for it, and the TD target
    multiplies it by (1 - terminal) = 0. Use `collate` as the DataLoader's collate_fn.
    """

    def __init__(self, path: str | os.PathLike, split: int = TRAIN):
        self.path = Path(path)
        with open_store(self.path) as store:
            self.info = _info(store)
            t = store.transitions(split)
            self.state = store.states()
            tokens_done = store.tokens_done()
        self.rows, self.frame, self.next_frame = t["chunk"], t["frame"], t["next_frame"]
        self.actions, self.reward, self.terminal = t["actions"], t["reward"], t["terminal"]
        bad = (self.next_frame < 0) & (self.terminal == 0)
        if bad.any():
            raise QGFError(
                f"{self.path}: chunk row {int(self.rows[bad][0])} is not terminal but has no next frame; the file is corrupt, re-run `qgf align`."
            )
        # A terminal chunk's next observation is its own (masked by 1 - d in the TD target).
        self.next_frame = np.where(self.next_frame < 0, self.frame, self.next_frame)
        needed = np.unique(np.concatenate([self.frame, self.next_frame]))
        missing = needed[~tokens_done[needed]] if len(needed) else needed
        if len(missing):
            raise QGFError(
                f"{self.path}: {len(missing)} frames used for training have no visual tokens yet; run `qgf extract {self.path}` to finish them."
            )
        self._file: ChunkStore | None = None
        self._pid: int | None = None

    def __len__(self) -> int:
        return len(self.frame)

    def _store(self) -> ChunkStore:
        # One handle per process: h5py handles must not cross a fork into DataLoader workers.
        if self._file is None or self._pid != os.getpid():
            self._file = open_store(self.path)
            self._pid = os.getpid()
        return self._file

    def _read_tokens(self, frames: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.asarray(self._store().tokens(frames), dtype=np.float32))

    def __getitems__(self, indices: list[int]) -> dict[str, torch.Tensor]:
        idx = np.asarray(indices, dtype=np.int64)
        frames, next_frames = self.frame[idx], self.next_frame[idx]
        tokens = self._read_tokens(np.concatenate([frames, next_frames]))
        n = len(idx)
        return {
            "state": torch.from_numpy(self.state[frames]),
            "tokens": tokens[:n],
            "actions": torch.from_numpy(self.actions[idx]),
            "reward": torch.from_numpy(self.reward[idx]),
            "terminal": torch.from_numpy(self.terminal[idx]),
            "next_state": torch.from_numpy(self.state[next_frames]),
            "next_tokens": tokens[n:],
        }

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        return {k: v[0] for k, v in self.__getitems__([int(index)]).items()}

    @staticmethod
    def collate(data):
        """DataLoader collate_fn: batches from `__getitems__` are already stacked."""
        if isinstance(data, dict):
            return data
        return torch.utils.data.default_collate(data)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_file"], state["_pid"] = None, None  # workers open their own handle
        return state


def monte_carlo_returns(frame, next_frame, reward, terminal, discount: float):
    """Discounted return of each chunk's episode from that chunk on: G = r if terminal, else discount * G(next).

    Arrays are per chunk (numpy); `next_frame` is the frame of the next chunk of the same episode (any
    value where terminal). Chunks are resolved in decreasing frame order, since a next frame always
    comes later in its episode. Returns float32 (C,).
    """
    frame, next_frame = np.asarray(frame), np.asarray(next_frame)
    reward, terminal = np.asarray(reward, dtype=np.float64), np.asarray(terminal).astype(bool)
    row_of_frame = {int(f): i for i, f in enumerate(frame)}
    returns = np.full(len(frame), np.nan)
    for i in np.argsort(-frame, kind="stable"):
        if terminal[i]:
            returns[i] = reward[i]
        else:
            j = row_of_frame.get(int(next_frame[i]))
            if j is None or np.isnan(returns[j]):
                raise ValueError(f"chunk at frame {int(frame[i])} points at frame {int(next_frame[i])}, which is not a later chunk of this split")
            returns[i] = reward[i] + discount * returns[j]
    return returns.astype(np.float32)


class TransitionView:
    """A split of the chunk store with each chunk's Monte-Carlo return added (key "return"), and the
    visual tokens held in memory when they are small (the simulator's 32 x 64 tokens: ~8 KB a frame),
    so training is not bound by HDF5 reads."""

    MAX_PRELOAD_BYTES = 2 * 1024**3

    def __init__(self, dataset, discount: float):
        self.dataset, self.info = dataset, dataset.info
        terminal = dataset.terminal.astype(bool)
        self.returns = monte_carlo_returns(dataset.frame, dataset.next_frame, dataset.reward, terminal, discount)
        frames = np.unique(np.concatenate([dataset.frame, dataset.next_frame]))
        n_tok, dim = self.info.token_shape
        self._tokens = None
        if len(frames) * n_tok * dim * 4 <= self.MAX_PRELOAD_BYTES:
            self._frame_row = np.full(int(frames.max()) + 1 if len(frames) else 0, -1, dtype=np.int64)
            self._frame_row[frames] = np.arange(len(frames))
            self._tokens = dataset._read_tokens(frames) if len(frames) else torch.zeros(0, n_tok, dim)

    def __len__(self) -> int:
        return len(self.dataset)

    def observation_keys(self) -> list[bytes]:
        """Per chunk, a digest of its observation (state and visual tokens): chunks drawn from one and the same
        observation, as the first chunks of a repeated scene are, share a key. Cached."""
        if getattr(self, "_keys", None) is None:
            d = self.dataset
            order = np.unique(d.frame)
            digest: dict[int, bytes] = {}
            for start in range(0, len(order), 1024):
                block = order[start:start + 1024]
                tokens = self._tokens[self._frame_row[block]] if self._tokens is not None else d._read_tokens(block)
                for f, z in zip(block, tokens.numpy()):
                    digest[int(f)] = hashlib.blake2b(d.state[f].tobytes() + z.tobytes(), digest_size=16).digest()
            self._keys = [digest[int(f)] for f in d.frame]
        return self._keys

    def same_observation_groups(self) -> list:
        """Rows of chunks drawn from one observation (`observation_keys`) whose returns differ: the only rows
        whose contrast says how Q should depend on the chunk with the state held fixed. Cached."""
        if getattr(self, "_groups", None) is None:
            rows_of: dict[bytes, list[int]] = {}
            for i, key in enumerate(self.observation_keys()):
                rows_of.setdefault(key, []).append(i)
            groups = [np.asarray(rows, dtype=np.int64) for rows in rows_of.values() if len(rows) > 1]
            self._groups = [rows for rows in groups if np.ptp(self.returns[rows]) > 0]
        return self._groups

    def contrast_batch(self, rng, n: int) -> dict:
        """`n` pairs (a, b) of chunks from one observation with different returns (see same_observation_groups)."""
        groups = self.same_observation_groups()
        a, b = np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64)
        for j, g in enumerate(rng.integers(len(groups), size=n)):
            rows = groups[g]
            a[j] = rows[rng.integers(len(rows))]
            other = rows[self.returns[rows] != self.returns[a[j]]]
            b[j] = other[rng.integers(len(other))]
        first, second = self.__getitems__(a.tolist()), self.__getitems__(b.tolist())
        return {"state": first["state"], "tokens": first["tokens"], "actions_a": first["actions"], "actions_b": second["actions"],
                "return_a": first["return"], "return_b": second["return"]}

    def __getitems__(self, indices):
        idx = np.asarray(indices, dtype=np.int64)
        if self._tokens is None:
            batch = self.dataset.__getitems__(indices)
        else:
            d = self.dataset
            frames, next_frames = d.frame[idx], d.next_frame[idx]
            t = torch
            batch = {
                "state": t.from_numpy(d.state[frames]),
                "tokens": self._tokens[self._frame_row[frames]],
                "actions": t.from_numpy(d.actions[idx]),
                "reward": t.from_numpy(d.reward[idx]),
                "terminal": t.from_numpy(d.terminal[idx]),
                "next_state": t.from_numpy(d.state[next_frames]),
                "next_tokens": self._tokens[self._frame_row[next_frames]],
            }
        batch["return"] = torch.from_numpy(self.returns[idx])
        return batch

    def __getitem__(self, index: int):
        return {k: v[0] for k, v in self.__getitems__([int(index)]).items()}

    @staticmethod
    def collate(data):
        return ChunkDataset.collate(data)

    def close(self) -> None:
        self.dataset.close()
