"""Training view of the chunk store: one IQL transition (s, z, a, r, d, s', z') per chunk.

The small arrays (indices, actions, rewards, states) are read once into memory; the visual tokens
(float16 on disk, float32 out) are read on demand from one h5py handle kept open per process / worker.
A DataLoader batch is read with one HDF5 selection (`__getitems__`), not one read per item.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import torch

from qgf_core.chunks.schema import TOKEN_FORM, TRAIN, VAL, check_schema, read_json_attr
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


def _attr_str(obj, key: str) -> str | None:
    value = obj.attrs.get(key)
    return value.decode() if isinstance(value, bytes) else value


def _check_tokens(f: h5py.File, path: Path) -> None:
    if "tokens" not in f:
        raise QGFError(f"{path} has no visual tokens (/tokens); run `qgf extract {path}` before `qgf train`.")
    token_form = _attr_str(f["tokens"], "token_form")
    if token_form != TOKEN_FORM:
        raise QGFError(
            f"{path} holds tokens of form {token_form!r} but this qgf trains on {TOKEN_FORM!r}; re-run `qgf extract {path}`."
        )
    store_policy = read_json_attr(f, "policy", {}) or {}
    token_policy = read_json_attr(f["tokens"], "policy", {}) or {}
    if store_policy.get("fingerprint") != token_policy.get("fingerprint"):
        raise QGFError(
            f"{path}: the tokens were extracted with policy {token_policy.get('name')!r} but the chunks were normalized "
            f"with policy {store_policy.get('name')!r}; re-run `qgf extract {path}` with the store's policy."
        )


def store_info(path: str | os.PathLike) -> ChunkStoreInfo:
    """Read and check the store's metadata (schema, tokens present and consistent) without loading data."""
    path = Path(path)
    if not path.exists():
        raise QGFError(f"Chunk store {path} does not exist; create it with `qgf align` and `qgf extract`.")
    with h5py.File(path, "r") as f:
        check_schema(f, path)
        _check_tokens(f, path)
        split = f["chunks/split"][:]
        n_tokens, token_dim = f["tokens"].shape[1:]
        return ChunkStoreInfo(
            path=str(path),
            policy=read_json_attr(f, "policy", {}) or {},
            token_form=_attr_str(f["tokens"], "token_form"),
            token_shape=(int(n_tokens), int(token_dim)),
            state_dim=int(f["frames/state"].shape[1]),
            action_dim=int(f["chunks/actions"].shape[2]),
            chunk_size=int(f["chunks/actions"].shape[1]),
            n_train=int((split == TRAIN).sum()),
            n_val=int((split == VAL).sum()),
        )


class ChunkDataset(torch.utils.data.Dataset):
    """IQL transitions of one split: dict(state, tokens, actions, reward, terminal, next_state, next_tokens).

    A terminal chunk has no next observation; its own observation stands in for it, and the TD target
    multiplies it by (1 - terminal) = 0. Use `collate` as the DataLoader's collate_fn.
    """

    def __init__(self, path: str | os.PathLike, split: int = TRAIN):
        self.path = Path(path)
        self.info = store_info(self.path)
        with h5py.File(self.path, "r") as f:
            rows = np.flatnonzero(f["chunks/split"][:] == split)
            self.rows = rows
            self.frame = f["chunks/frame"][:][rows].astype(np.int64)
            self.next_frame = f["chunks/next_frame"][:][rows].astype(np.int64)
            self.actions = np.ascontiguousarray(f["chunks/actions"][:][rows], dtype=np.float32)
            self.reward = f["chunks/reward"][:][rows].astype(np.float32)
            self.terminal = f["chunks/terminal"][:][rows].astype(np.float32)
            self.state = np.asarray(f["frames/state"][:], dtype=np.float32)
            tokens_done = f["tokens_done"][:] if "tokens_done" in f else np.zeros(len(self.state), np.uint8)
        bad = (self.next_frame < 0) & (self.terminal == 0)
        if bad.any():
            raise QGFError(
                f"{self.path}: chunk row {int(rows[bad][0])} is not terminal but has no next frame; the file is corrupt, re-run `qgf align`."
            )
        # A terminal chunk's next observation is its own (masked by 1 - d in the TD target).
        self.next_frame = np.where(self.next_frame < 0, self.frame, self.next_frame)
        needed = np.unique(np.concatenate([self.frame, self.next_frame]))
        missing = needed[tokens_done[needed] == 0] if len(needed) else needed
        if len(missing):
            raise QGFError(
                f"{self.path}: {len(missing)} frames used for training have no visual tokens yet; run `qgf extract {self.path}` to finish them."
            )
        self._file: h5py.File | None = None
        self._pid: int | None = None

    def __len__(self) -> int:
        return len(self.frame)

    def _tokens(self) -> h5py.Dataset:
        # One handle per process: h5py handles must not cross a fork into DataLoader workers.
        if self._file is None or self._pid != os.getpid():
            self._file = h5py.File(self.path, "r")
            self._pid = os.getpid()
        return self._file["tokens"]

    def _read_tokens(self, frames: np.ndarray) -> torch.Tensor:
        unique, inverse = np.unique(frames, return_inverse=True)  # h5py wants increasing, unique indices
        block = self._tokens()[unique]
        return torch.from_numpy(np.asarray(block, dtype=np.float32)[inverse.reshape(-1)])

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
