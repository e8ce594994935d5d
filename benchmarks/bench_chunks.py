"""Chunk-store throughput and size: `align` frames/s, `extract` frames/s, bytes per 1,000 chunks.

Writes a synthetic recording (real LeRobotDataset via tests/recording_factory.py, not timed), aligns
it with the tiny SmolVLA's statistics and extracts its visual tokens, timing both. Image content
matters for gzip: `--images synthetic` (default) is a gradient with a moving block and +-4 sensor-like
noise, `--images sim` renders the built-in MuJoCo simulator (noise-free). File size per 1,000 chunks is measured for the tiny policy (tokens 128 x 64)
and estimated for smolvla_base (tokens 128 x 960 float16 = 245,760 bytes per frame, added to the
measured non-token bytes); the estimate is arithmetic, marked as such in the JSON.
Results: benchmarks/results/chunks.json.

    .venv/bin/python benchmarks/bench_chunks.py                      # 6 episodes x 150 frames, a chunk every 10, 128 px
    .venv/bin/python benchmarks/bench_chunks.py --images sim --out benchmarks/results/chunks_sim.json
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

from _common import environment, parser, set_threads, write_result

BASE_TOKENS = (128, 960)  # smolvla_base, two 512 px cameras


def sim_like_frames(length: int, hw: int, seed: int):
    """Per frame (body, wrist) uint8 images: a gradient background, a block that moves, mild noise."""
    import numpy as np

    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:hw, 0:hw]
    base = np.stack([x * 255 // hw, y * 255 // hw, (x + y) * 127 // hw], -1).astype(np.int16)
    for i in range(length):
        img = base.copy()
        c = int(hw * (0.2 + 0.6 * i / max(length - 1, 1)))
        img[c - hw // 10 : c + hw // 10, hw // 3 : hw // 3 + hw // 5] = (200, 40, 40)
        for cam_shift in (0, hw // 4):
            noisy = np.roll(img, cam_shift, axis=1) + rng.integers(-4, 5, img.shape)
            yield np.clip(noisy, 0, 255).astype(np.uint8)


def sim_frames(length: int, hw: int, seed: int):
    """Real renders of the built-in simulator (body, wrist) while the arm sweeps around its start pose."""
    import numpy as np

    from qgf_core.sim.env import BottleToBoxEnv

    env = BottleToBoxEnv(image_size=hw)
    obs, _ = env.reset(seed=seed)
    start = obs["agent_pos"].copy()
    try:
        for i in range(length):
            for cam in ("body", "wrist"):
                yield obs["pixels"][cam]
            action = start.copy()
            action[:7] += 0.4 * np.sin(0.05 * i + np.arange(7))
            action[7] = float(i > length // 2)
            obs, *_ = env.step(action)
    finally:
        env.close()


def make_bench_recording(root: Path, episodes: int, length: int, hw: int, replan: int, identity: dict, images: str) -> Path:
    """Like tests/recording_factory.make_recording, with sim-like or simulator-rendered images."""
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from qgf_core.rollouts.labels import set_label
    from qgf_core.rollouts.session import EpisodeRecord, Session, write_session
    from recording_factory import TASK, features

    ds = LeRobotDataset.create(repo_id=f"local/{root.name}", root=root, fps=15, features=features((hw, hw)), use_videos=False)
    outcomes = []
    for e in range(episodes):
        frames = sim_frames(length, hw, seed=e) if images == "sim" else sim_like_frames(length, hw, seed=e)
        for i in range(length):
            produced = i % replan == 0
            ds.add_frame({
                "observation.images.body": next(frames), "observation.images.wrist": next(frames),
                "observation.state": np.full(8, 0.01 * i, np.float32), "action": np.full(8, 0.01 * i, np.float32),
                "chunk.actions": np.full((50, 8), 0.1 if produced else 0.0, np.float32),
                "chunk.produced": np.array([1.0 if produced else 0.0], np.float32), "task": TASK,
            })
        ds.save_episode()
        outcomes.append("success" if e % 2 == 0 else "failure")
    ds.finalize()
    write_session(root, Session(condition="bench", policy=identity, replan_every=replan,
                                episodes=[EpisodeRecord(episode_index=e, steps=length) for e in range(episodes)]))
    for e, o in enumerate(outcomes):
        set_label(root, e, o, "simulator")
    return root


def main() -> None:
    ap = parser(__doc__, "chunks", threads=1, device="cpu")
    ap.add_argument("--episodes", type=int, default=6, help="episodes in the synthetic recording")
    ap.add_argument("--length", type=int, default=150, help="frames per episode (15 Hz)")
    ap.add_argument("--replan", type=int, default=10, help="a chunk every K frames")
    ap.add_argument("--hw", type=int, default=128, help="camera image height = width")
    ap.add_argument("--batch-size", type=int, default=32, help="extract batch size")
    ap.add_argument("--images", choices=("synthetic", "sim"), default="synthetic",
                    help="camera content: synthetic (gradient, moving block, +-4 noise) or renders of the built-in simulator")
    args = ap.parse_args()

    import h5py
    import torch

    set_threads(args.threads)
    from qgf_core.chunks.align import align
    from qgf_core.chunks.extract import extract
    from qgf_core.policy.loading import load_policy
    from qgf_core.policy.tiny import build_tiny_policy

    with tempfile.TemporaryDirectory(prefix="bench_chunks_") as tmp:
        tmp = Path(tmp)
        policy = load_policy(build_tiny_policy(tmp / "tiny_policy"), device=args.device)
        t = time.perf_counter()
        raw = make_bench_recording(tmp / "raw" / "bench", args.episodes, args.length, args.hw, args.replan, policy.identity, args.images)
        record_s = time.perf_counter() - t
        store = tmp / "chunks.h5"
        a = align([raw], store, policy=policy)
        size_aligned = store.stat().st_size
        x = extract(store, policy, batch_size=args.batch_size)
        size_tokens = store.stat().st_size
        with h5py.File(store) as f:
            chunks = int(f["chunks/frame"].shape[0])
            frames = int(f["frames/state"].shape[0])
            image_bytes = sum(f[f"frames/images/{c}"].id.get_storage_size() for c in ("body", "wrist"))
            raw_image_bytes = sum(f[f"frames/images/{c}"].size for c in ("body", "wrist"))
            token_bytes = f["tokens"].id.get_storage_size()

    per_k = 1000 / chunks
    base_token_bytes = frames * BASE_TOKENS[0] * BASE_TOKENS[1] * 2
    result = {
        "benchmark": "chunks",
        "environment": environment(args.device),
        "setup": vars(args) | {"frames": frames, "chunks": chunks, "image_content": "built-in simulator renders" if args.images == "sim" else "synthetic (gradient, moving block, +-4 noise)"},
        "recording_write_s": round(record_s, 2),
        "align": {"frames": a.frames, "write_s": round(a.write_seconds, 3), "frames_per_s": round(a.frames_per_s, 1),
                  "call_s_with_loading": round(a.seconds, 2)},
        "extract": {"frames": x.computed, "s": round(x.seconds, 3), "frames_per_s": round(x.frames_per_s, 1),
                    "token_shape": list(x.token_shape), "batch_size": args.batch_size},
        "size_per_1000_chunks_bytes": {
            "tiny_measured_without_tokens": round(size_aligned * per_k),
            "tiny_measured_with_tokens": round(size_tokens * per_k),
            "images_gzip_measured": round(image_bytes * per_k),
            "images_uncompressed": round(raw_image_bytes * per_k),
            "tiny_tokens_measured": round(token_bytes * per_k),
            "smolvla_base_tokens_estimated": round(base_token_bytes * per_k),
            "smolvla_base_total_estimated": round((size_aligned + base_token_bytes) * per_k),
            "note": f"estimated = measured file without tokens + frames x {BASE_TOKENS[0]}x{BASE_TOKENS[1]} x 2 bytes; "
                    f"images at {args.hw} px (smolvla_base cameras are usually larger)",
        },
    }
    print(json.dumps(result, indent=2, default=str))
    write_result(args.out, result)


if __name__ == "__main__":
    main()
