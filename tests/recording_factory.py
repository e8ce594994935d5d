"""Tiny recording sessions on disk, as `qgf record` writes them (docs/architecture.md, "A recording session").

    from recording_factory import make_recording          # pytest puts tests/ on sys.path
    path = make_recording(tmp_path / "raw" / "s1", [(120, "success"), (80, "failure")], policy=identity)

Frame values are recognisable, so tests can check which frame went where: raw state of frame i of
episode e is `100 * e + i` on every joint, the executed action is `100 * e + i + 0.5`, the sampler's
chunk stored on a chunk frame is `1000 * e + i` everywhere, and the wrist image is filled with
`(7 * e + i) % 256`. Images are 16 x 16 unless told.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

TASK = "put the water bottle into the box"


def features(hw=(16, 16), *, sampler: bool = True, use_videos: bool = False) -> dict:
    kind = "video" if use_videos else "image"
    image = {"dtype": kind, "shape": (*hw, 3), "names": ["height", "width", "channels"]}
    feats = {
        "observation.images.body": dict(image),
        "observation.images.wrist": dict(image),
        "observation.state": {"dtype": "float32", "shape": (8,), "names": None},
        "action": {"dtype": "float32", "shape": (8,), "names": None},
    }
    if sampler:
        feats["chunk.actions"] = {"dtype": "float32", "shape": (50, 8), "names": None}
        feats["chunk.produced"] = {"dtype": "float32", "shape": (1,), "names": None}
    return feats


def wrist_value(episode: int, frame: int) -> int:
    return (7 * episode + frame) % 256


def make_recording(
    root: str | Path,
    episodes: list[tuple[int, str | None]],
    *,
    policy: dict | None,
    replan_every: int = 50,
    sampler: bool = True,
    use_videos: bool = False,
    hw: tuple[int, int] = (16, 16),
    session: bool = True,
    seed: int = 0,
) -> Path:
    """Write a LeRobotDataset with one episode per (length, outcome); outcome None leaves it unlabelled."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from qgf_core.rollouts.labels import set_label
    from qgf_core.rollouts.session import EpisodeRecord, Session, write_session

    root = Path(root)
    rng = np.random.default_rng(seed)
    ds = LeRobotDataset.create(repo_id=f"local/{root.name}", root=root, fps=15,
                               features=features(hw, sampler=sampler, use_videos=use_videos), use_videos=use_videos)
    for e, (length, _) in enumerate(episodes):
        for i in range(length):
            frame = {
                "observation.images.body": rng.integers(0, 256, (*hw, 3), dtype=np.uint8),
                "observation.images.wrist": np.full((*hw, 3), wrist_value(e, i), np.uint8),
                "observation.state": np.full(8, 100 * e + i, np.float32),
                "action": np.full(8, 100 * e + i + 0.5, np.float32),
                "task": TASK,
            }
            if sampler:
                produced = i % replan_every == 0
                frame["chunk.actions"] = np.full((50, 8), 1000 * e + i if produced else 0, np.float32)
                frame["chunk.produced"] = np.array([1.0 if produced else 0.0], np.float32)
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    if session:
        write_session(root, Session(
            condition="baseline", policy=policy or {}, replan_every=replan_every, seed=seed,
            episodes=[EpisodeRecord(episode_index=e, sim_outcome=o, steps=n) for e, (n, o) in enumerate(episodes)],
        ))
    for e, (_, outcome) in enumerate(episodes):
        if outcome is not None:
            set_label(root, e, outcome, "simulator")
    return root


# A tiny policy whose statistics are not the identity, so tests can tell normalized from raw values.
STATE_MEAN, STATE_STD = 10.0, 2.0
ACTION_MEAN, ACTION_STD = 5.0, 4.0


def stats_policy_dir(base: str | Path) -> Path:
    """Build (once per pytest session: `base` is the session's basetemp) a tiny SmolVLA with known statistics."""
    import torch

    from qgf_core.policy.tiny import build_tiny_policy

    torch.set_num_threads(1)
    out = Path(base) / "stats_policy" / "tiny_stats_smolvla"
    if not (out / "model.safetensors").is_file():
        stats = {
            "observation.state": {"mean": [STATE_MEAN] * 8, "std": [STATE_STD] * 8},
            "action": {"mean": [ACTION_MEAN] * 8, "std": [ACTION_STD] * 8},
        }
        build_tiny_policy(out, dataset_stats=stats, seed=1)
    return out
