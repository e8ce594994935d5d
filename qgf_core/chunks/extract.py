"""`qgf extract`: frozen SmolVLA visual tokens z for every stored frame, float16, into /tokens.

The tokens come from `FrozenPolicy.visual_tokens` on a batch built by `FrozenPolicy.batch_from_observations`:
lerobot's preprocessor and `prepare_images`, then the same `embed_image` (vision encoder + connector)
that the sampler runs, before the sqrt(D) scale ("connector-unscaled"). So the critic is trained on
exactly the z that guided sampling hands it.

Resumable by construction: /tokens is allocated in full when first created (no HDF5 metadata changes
afterwards, so an interrupted write cannot break the file), a batch's tokens are written before its
/tokens_done flags, and the file is flushed after every batch. A second run computes only frames
whose flag is 0.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from qgf_core.chunks.schema import TOKEN_FORM
from qgf_core.errors import QGFError

DEFAULT_BATCH_SIZE = 32


@dataclass
class ExtractSummary:
    """What one `extract` call did."""

    path: Path  # the chunk store
    frames: int  # frames in the store
    already_done: int  # frames that had tokens before this call
    computed: int  # frames computed by this call
    token_shape: tuple[int, int]  # (N, D) tokens per frame
    seconds: float  # wall time spent computing and writing tokens
    frames_per_s: float  # computed frames per second

    @property
    def complete(self) -> bool:
        return self.already_done + self.computed == self.frames


def _resolve_policy(policy, store, device: str):
    """The policy that normalized the store, unless another is given (then it must be the same one)."""
    from qgf_core.policy.loading import resolve_policy

    policy = resolve_policy(
        policy, {store.path: store.policy}, made="aligned", device=device,
        remedy="tokens must come from the same policy, so pass that one or re-run `qgf align --policy` with this one",
    )
    if policy.token_form != TOKEN_FORM:
        raise QGFError(f"The policy gives tokens of form {policy.token_form!r} but chunk stores hold {TOKEN_FORM!r}; update qgf.")
    return policy


def _ensure_tokens(store, policy) -> None:
    """Create /tokens (allocated in full) and /tokens_done on first use; else check they match `policy`."""
    from qgf_core.chunks.store import create_tokens

    f = store.f
    shape = (store.num_frames, *policy.token_shape)
    if "tokens" in f:
        made_by = store.tokens_policy or {}
        if made_by.get("fingerprint") != policy.identity.get("fingerprint") or store.token_form != policy.token_form:
            raise QGFError(
                f"{store.path} already holds tokens from policy {made_by.get('name')!r} ({made_by.get('fingerprint')}, "
                f"form {store.token_form!r}), not {policy.identity.get('name')!r} ({policy.identity.get('fingerprint')}); "
                "use that policy, or re-run `qgf align` to start a fresh store."
            )
        if tuple(f["tokens"].shape) != shape or "tokens_done" not in f:
            raise QGFError(f"{store.path}: /tokens has shape {tuple(f['tokens'].shape)}, expected {shape}; re-run `qgf align` to rebuild the store.")
        return
    create_tokens(f, store.num_frames, policy.token_shape, policy.identity, policy.token_form)


def frame_observations(store, rows: np.ndarray, camera_keys: list[str]) -> list[dict]:
    """Stored frames as the raw observations the policy takes (uint8 HxWx3 per camera).

    The state is zeros: z depends on the images only, and the stored state is already normalized.
    """
    from qgf_core.chunks.align import IMAGE_PREFIX

    cams = store.cameras
    images = {}
    for key in camera_keys:
        cam = key[len(IMAGE_PREFIX):] if key.startswith(IMAGE_PREFIX) else key
        if cam not in cams:
            raise QGFError(f"The policy needs camera {cam!r} but {store.path} holds cameras {cams}; align data recorded with it.")
        images[key] = store.images(cam, rows)
    state = np.zeros(store.state_dim, dtype=np.float32)
    return [{**{k: v[i] for k, v in images.items()}, "observation.state": state} for i in range(len(rows))]


def _selection(rows: np.ndarray):
    """A slice when the rows are consecutive (one hyperslab, much faster in h5py), else the rows."""
    if rows[-1] - rows[0] + 1 == rows.size:
        return slice(int(rows[0]), int(rows[-1]) + 1)
    return rows


def extract(
    store_path: str | Path,
    policy=None,
    *,
    batch_size: int = DEFAULT_BATCH_SIZE,
    device: str = "auto",
    max_frames: int | None = None,
    console=None,
) -> ExtractSummary:
    """Compute the missing visual tokens of a chunk store, in place, `batch_size` frames at a time.

    `policy`: a FrozenPolicy, a checkpoint spec, or None for the policy recorded in the store (its
    fingerprint must match the store's in every case). `max_frames` stops after that many frames
    (what an interrupted run leaves behind); the next call continues.
    """
    import torch

    from qgf_core.chunks.store import open_store
    from qgf_core.progress import progress

    if batch_size < 1:
        raise QGFError(f"--batch-size must be at least 1, got {batch_size}.")
    path = Path(store_path)
    with open_store(path, "r+") as store:
        policy = _resolve_policy(policy, store, device)
        _ensure_tokens(store, policy)
        done = store.tokens_done()
        todo = np.flatnonzero(~done)
        if max_frames is not None:
            todo = todo[: max(0, int(max_frames))]
        tokens, flags = store.f["tokens"], store.f["tokens_done"]
        t0 = time.perf_counter()
        computed = 0
        with progress(console) as bar:
            task = bar.add_task("extract", total=done.size, completed=int(done.sum()), info="")
            for start in range(0, todo.size, batch_size):
                rows = todo[start : start + batch_size]
                batch = policy.batch_from_observations(frame_observations(store, rows, policy.camera_keys))
                with torch.inference_mode():
                    z = policy.visual_tokens(batch)
                sel = _selection(rows)
                tokens[sel] = z.detach().to("cpu", torch.float16).numpy()
                flags[sel] = 1  # only after the tokens are written
                store.f.flush()
                computed += rows.size
                rate = computed / max(time.perf_counter() - t0, 1e-9)
                bar.update(task, advance=rows.size, info=f"{rate:,.1f} frames/s")
        seconds = time.perf_counter() - t0
        return ExtractSummary(
            path=path, frames=int(done.size), already_done=int(done.sum()), computed=computed,
            token_shape=tuple(policy.token_shape), seconds=seconds, frames_per_s=computed / max(seconds, 1e-9),
        )
