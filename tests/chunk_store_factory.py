"""Build small synthetic chunk stores with h5py, exactly following docs/architecture.md ("The chunk store").

Shared by tests that need a chunk store without running `qgf align` / `qgf extract`:

    from chunk_store_factory import make_chunk_store   # pytest puts tests/ on sys.path
    path = make_chunk_store(tmp_path / "chunks.h5", episodes=6, token_shape=(8, 16))

Episodes alternate success / failure; chunks are produced every `replan_every` frames; the reward rule
is the paper's (a chunk whose 50-step window contains the episode's last frame is terminal, reward 1
iff the episode succeeded; otherwise its next frame is the next chunk's frame). Every
`val_every`-th episode is in the validation split. With `scene_repeats` K, K consecutive episodes start
from one identical observation (state and tokens of their first frame), as `qgf record --scene-repeats`
gives, and every `val_every`-th scene is in the validation split.
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

POLICY = {"name": "tiny-test-policy", "path": "/nowhere/tiny-test-policy", "fingerprint": "0123456789abcdef"}


def make_chunk_store(
    path: str | Path,
    *,
    episodes: int = 6,
    frames_per_episode: int = 120,
    replan_every: int = 25,
    chunk_size: int = 50,
    state_dim: int = 8,
    action_dim: int = 8,
    token_shape: tuple[int, int] = (8, 16),
    cameras: tuple[str, ...] = ("body", "wrist"),
    image_hw: tuple[int, int] = (8, 8),
    val_every: int = 3,
    with_tokens: bool = True,
    tokens_done: bool = True,
    policy: dict | None = None,
    token_form: str = "connector-unscaled",
    token_policy: dict | None = None,
    seed: int = 0,
    scene_repeats: int = 1,
) -> Path:
    path = Path(path)
    rng = np.random.default_rng(seed)
    policy = policy or POLICY
    token_policy = token_policy or policy
    n_frames = episodes * frames_per_episode
    outcomes = ["success" if e % 2 == 0 else "failure" for e in range(episodes)]
    scene = np.arange(episodes) // scene_repeats  # a repeated scene stays on one side of the split
    ep_split = np.array([1 if (s % val_every) == val_every - 1 else 0 for s in scene], np.uint8)

    chunk_frame, chunk_next, chunk_reward, chunk_terminal, chunk_episode = [], [], [], [], []
    for e in range(episodes):
        start, last = e * frames_per_episode, e * frames_per_episode + frames_per_episode - 1
        produced = list(range(start, last + 1, replan_every))
        for i, f in enumerate(produced):
            terminal = f + chunk_size - 1 >= last
            chunk_frame.append(f)
            chunk_next.append(-1 if terminal else produced[i + 1])
            chunk_terminal.append(int(terminal))
            chunk_reward.append(1.0 if terminal and outcomes[e] == "success" else 0.0)
            chunk_episode.append(e)
    n_chunks = len(chunk_frame)

    with h5py.File(path, "w") as f:
        f.attrs["schema"] = "qgf-chunks"
        f.attrs["schema_version"] = 1
        f.attrs["qgf_version"] = "0.1.0"
        f.attrs["policy"] = json.dumps(policy)
        f.attrs["chunk_source"] = "sampler"
        f.attrs["chunk_size"] = chunk_size
        f.attrs["action_dim"] = action_dim
        f.attrs["state_dim"] = state_dim
        f.attrs["fps"] = 15
        f.attrs["cameras"] = json.dumps(list(cameras))
        f.attrs["split_seed"] = seed
        f.attrs["created_at"] = "2026-01-01T00:00:00+00:00"

        frames = f.create_group("frames")
        images = frames.create_group("images")
        for cam in cameras:
            images.create_dataset(
                cam,
                data=rng.integers(0, 256, size=(n_frames, *image_hw, 3), dtype=np.uint8),
                compression="gzip",
                chunks=(1, *image_hw, 3),
            )
        state = rng.standard_normal((n_frames, state_dim)).astype(np.float32)
        firsts = np.arange(episodes) * frames_per_episode
        scene_first = firsts[(np.arange(episodes) // scene_repeats) * scene_repeats]
        state[firsts] = state[scene_first]
        frames["state"] = state
        frames["episode"] = np.repeat(np.arange(episodes, dtype=np.int64), frames_per_episode)
        frames["frame_index"] = np.tile(np.arange(frames_per_episode, dtype=np.int64), episodes)

        chunks = f.create_group("chunks")
        chunks["frame"] = np.array(chunk_frame, np.int64)
        chunks["next_frame"] = np.array(chunk_next, np.int64)
        chunks["actions"] = rng.standard_normal((n_chunks, chunk_size, action_dim)).astype(np.float32)
        chunks["reward"] = np.array(chunk_reward, np.float32)
        chunks["terminal"] = np.array(chunk_terminal, np.uint8)
        chunks["episode"] = np.array(chunk_episode, np.int64)
        chunks["split"] = ep_split[np.array(chunk_episode)]

        eps = f.create_group("episodes")
        eps.create_dataset("dataset", data=np.array([f"session-{e // 3}" for e in range(episodes)], dtype=h5py.string_dtype()))
        eps["episode_index"] = np.arange(episodes, dtype=np.int64) % 3
        eps.create_dataset("outcome", data=np.array(outcomes, dtype=h5py.string_dtype()))
        eps["split"] = ep_split

        if with_tokens:
            token_data = rng.standard_normal((n_frames, *token_shape)).astype(np.float16)
            token_data[firsts] = token_data[scene_first]
            tokens = f.create_dataset(
                "tokens",
                data=token_data,
                chunks=(1, *token_shape),
            )
            tokens.attrs["policy"] = json.dumps(token_policy)
            tokens.attrs["token_form"] = token_form
            f["tokens_done"] = np.full(n_frames, 1 if tokens_done else 0, np.uint8)
    return path
