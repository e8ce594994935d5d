"""Saving one episode into a growing session: `RolloutWriter`'s cached reopen against lerobot's plain one.

`qgf record` finalizes every episode (so a kill loses at most the one in progress) and reopens the
dataset for the next: lerobot's `LeRobotDataset.resume` re-reads every episode's metadata file through
`datasets`, which also caches a fresh arrow copy of all of them each time (O(episodes) time and disk
per save). The writer reads only the new file. This records --episodes small episodes (two 64 x 64
cameras, --frames frames each) with the writer and, after every --every episodes, times both reopens
on the same files side by side, with the disk the `datasets` cache grew by.

    .venv/bin/python benchmarks/bench_save.py                    # 200 episodes, a figure every 50
    .venv/bin/python benchmarks/bench_save.py --episodes 300 --every 100

Writes benchmarks/results/save.json (atomically).
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import environment, parser, write_result


def _tree_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def main() -> None:
    ap = parser(__doc__, "save")
    ap.add_argument("--episodes", type=int, default=200, help="episodes to record")
    ap.add_argument("--every", type=int, default=50, help="time both reopens after every this many episodes")
    ap.add_argument("--frames", type=int, default=30, help="frames per episode")
    args = ap.parse_args()

    work = Path(tempfile.mkdtemp(prefix="qgf-bench-save-"))
    os.environ["HF_DATASETS_CACHE"] = str(work / "datasets-cache")  # lerobot's reopen caches here, measured below
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from recording_factory import features

    from qgf_core.rollouts.dataset import RolloutWriter, repo_id_for

    root = work / "session"
    writer = RolloutWriter(root, features((64, 64)))
    rng = np.random.default_rng(0)
    rows = []
    try:
        for episode in range(args.episodes):
            for _ in range(args.frames):
                frame = {"observation.images.body": rng.integers(0, 255, (64, 64, 3), dtype=np.uint8),
                         "observation.images.wrist": rng.integers(0, 255, (64, 64, 3), dtype=np.uint8),
                         "observation.state": rng.standard_normal(8).astype(np.float32),
                         "action": rng.standard_normal(8).astype(np.float32),
                         "chunk.actions": None, "chunk.produced": np.zeros(1, np.float32),
                         "task": "put the water bottle into the box"}
                writer.add_frame(frame)
            writer.save_episode()
            n = episode + 1
            if n % args.every and n != args.episodes:
                continue
            t0 = time.perf_counter()
            writer._open()  # what the next episode's first frame does
            cached = time.perf_counter() - t0
            cache_before = _tree_bytes(work / "datasets-cache") if (work / "datasets-cache").exists() else 0
            t0 = time.perf_counter()
            plain = LeRobotDataset.resume(repo_id_for(root), root=root, video_backend="pyav")
            lerobot = time.perf_counter() - t0
            plain.finalize()  # nothing buffered: writes nothing
            grew = _tree_bytes(work / "datasets-cache") - cache_before
            rows.append({"episodes": n, "cached_reopen_s": cached, "lerobot_reopen_s": lerobot, "lerobot_cache_bytes": grew})
            print(f"{n:5d} episodes: reopen {cached * 1000:7.1f} ms cached, {lerobot * 1000:7.1f} ms lerobot "
                  f"({lerobot / cached:5.1f}x), lerobot's datasets cache +{grew / 1e6:.2f} MB", flush=True)
        writer.close()
    finally:
        shutil.rmtree(work, ignore_errors=True)
    write_result(args.out, {"benchmark": "save", "environment": environment(), "args": {k: str(v) for k, v in vars(args).items()},
                            "rows": rows})


if __name__ == "__main__":
    main()
