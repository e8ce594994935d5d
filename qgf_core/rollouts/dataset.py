"""The LeRobotDataset (v3) of one recording session: feature spec, create / resume-append, read back.

Features follow docs/architecture.md: the cameras, `observation.state`, `action` (what was executed),
and per frame the sampler's normalized chunk (`chunk.actions`, zeros where no chunk was produced),
its flag `chunk.produced` (float32 0/1) and the guidance diagnostics `chunk.q_unguided` /
`chunk.q_guided` (NaN when unguided or no chunk).

lerobot 0.6.1 keeps one parquet writer open across episodes and writes the parquet footer and the
buffered episode metadata only in `finalize()`: a killed process would leave every episode of the
session unreadable. `RolloutWriter` therefore finalizes after every saved episode and reopens the
dataset with `LeRobotDataset.resume` for the next one (one parquet file per episode, which lerobot
reads as any other multi-file dataset), so a kill loses at most the episode in progress.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from qgf_core.errors import QGFError

FPS = 15
CHUNK_SIZE = 50
CHUNK_KEYS = ("chunk.actions", "chunk.produced", "chunk.q_unguided", "chunk.q_guided")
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
) -> dict[str, dict]:
    """Feature spec: `observation.images.<camera>` (H, W, 3), state, action, and the chunk features."""
    features: dict[str, dict] = {}
    for name, (height, width) in cameras.items():
        features[f"observation.images.{name}"] = camera_feature(height, width, use_videos)
    features["observation.state"] = {"dtype": "float32", "shape": (len(state_names),), "names": list(state_names)}
    features["action"] = {"dtype": "float32", "shape": (len(action_names),), "names": list(action_names)}
    features.update(chunk_features(len(action_names), chunk_size))
    return features


def rollout_frame(observation: dict[str, Any], action: np.ndarray, chunk: "Any | None", task: str) -> dict:
    """One dataset frame from the policy-keyed observation, the executed action and the chunk (if produced).

    `chunk` is a `ChunkOutput` (or None on frames that executed an older chunk's actions).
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
        table = pq.read_table(path, columns=["episode_index", "length"]).to_pydict()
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


def _is_default_feature(key: str) -> bool:
    return key in ("timestamp", "frame_index", "episode_index", "index", "task_index")


class RolloutWriter:
    """Appends whole episodes to a LeRobotDataset; every saved episode is finalized on disk at once.

    Usage: `add_frame(...)` for each frame, then `save_episode()` (or `discard_episode()`).
    """

    def __init__(self, root: Path, features: dict[str, dict], *, fps: int = FPS, robot_type: str | None = None, resume: bool = False):
        import datasets
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        datasets.disable_progress_bars()  # one "Map" bar per saved episode would bury the recording's own bar
        self.root = Path(root)
        self.repo_id = repo_id_for(self.root)
        self.features = features
        self._dataset: LeRobotDataset | None = None
        self._zeros_chunk = np.zeros(features["chunk.actions"]["shape"], dtype=np.float32)
        use_videos = any(spec["dtype"] == "video" for spec in features.values())
        if resume:
            info = read_info(self.root)
            if int(info.get("fps", fps)) != fps:
                raise QGFError(f"{self.root} was recorded at {info.get('fps')} fps, this run records at {fps}; use a new --name.")
            check_same_features(self.root, info["features"], features)
            self.features = {k: v for k, v in info["features"].items() if not _is_default_feature(k)}
            self._remove_unsaved_frames()
        else:
            if self.root.exists() and any(self.root.iterdir()):
                raise QGFError(f"{self.root} already exists and is not empty; pass --resume to append or choose another --name/--out.")
            if self.root.exists():
                self.root.rmdir()  # lerobot's create() wants to make the directory itself
            self._dataset = LeRobotDataset.create(
                repo_id=self.repo_id, fps=fps, features=features, root=self.root,
                robot_type=robot_type, use_videos=use_videos, video_backend="pyav",
            )
            self._dataset.finalize()  # an empty, valid dataset on disk before the first episode
            self._dataset = None

    @property
    def num_episodes(self) -> int:
        return int(read_info(self.root)["total_episodes"])

    def _open(self):
        if self._dataset is None:
            from lerobot.datasets.lerobot_dataset import LeRobotDataset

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
        self._open().add_frame(frame)

    def save_episode(self) -> int:
        """Write the buffered episode and finalize the files; returns its episode index."""
        import datasets

        dataset = self._open()
        index = dataset.meta.total_episodes
        datasets.disable_progress_bars()  # lerobot turns them back on after each of its own calls
        dataset.save_episode()
        dataset.finalize()
        self._dataset = None
        return index

    def discard_episode(self) -> None:
        if self._dataset is not None:
            if self._dataset.has_pending_frames():
                self._dataset.clear_episode_buffer()
            self._dataset.finalize()
            self._dataset = None
        self._remove_unsaved_frames()

    def close(self) -> None:
        self.discard_episode()


def open_dataset(root: Path, **kwargs):
    """Read a recorded session with lerobot's own `LeRobotDataset` (offline, from `root`)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    read_info(root)
    return LeRobotDataset(repo_id_for(root), root=root, video_backend="pyav", **kwargs)
