"""Record scripted-expert demonstrations in the simulator as a LeRobotDataset (v3).

Episodes run in worker processes (rendering dominates on CPU); the main process writes frames in
episode order so the dataset is the same for a given seed whatever the worker count.
"""

from __future__ import annotations

import multiprocessing as mp
from dataclasses import asdict
from pathlib import Path

import numpy as np

from qgf_core.base_policy.configuration_base_policy import DemoConfig

FPS = 15


def _sim_config(cfg: DemoConfig):
    from qgf_core.sim.configuration_sim import SimConfig

    overrides = {"image_size": cfg.image_size}
    if cfg.bottle_jitter_m is not None:
        overrides["bottle_jitter_m"] = cfg.bottle_jitter_m
    if cfg.box_jitter_m is not None:
        overrides["box_jitter_m"] = cfg.box_jitter_m
    return SimConfig(**overrides)


def run_expert_episode(args: tuple[dict, int]) -> dict:
    """One expert episode -> arrays (runs in a worker; builds its own env)."""
    cfg_dict, seed = args
    from qgf_core.sim.env import BottleToBoxEnv
    from qgf_core.sim.expert import ScriptedExpert

    cfg = DemoConfig(**cfg_dict)
    env = BottleToBoxEnv(_sim_config(cfg))
    try:
        expert = ScriptedExpert(env)
        obs, info = env.reset(seed=seed)
        expert.reset()
        frames = {"body": [], "wrist": [], "state": [], "action": []}
        outcome = None
        while outcome is None:
            action = np.asarray(expert.act(obs), dtype=np.float32)
            frames["body"].append(obs["pixels"]["body"])
            frames["wrist"].append(obs["pixels"]["wrist"])
            frames["state"].append(np.asarray(obs["agent_pos"], dtype=np.float32))
            frames["action"].append(action)
            obs, _, terminated, truncated, info = env.step(action)
            outcome = info.get("outcome")
            if (terminated or truncated) and outcome is None:
                outcome = "failure"
        return {"seed": seed, "outcome": outcome, **{k: np.stack(v) for k, v in frames.items()}}
    finally:
        env.close()


def demo_features(image_size: int) -> dict:
    shape = (image_size, image_size, 3)
    names = [f"joint_{i}" for i in range(7)] + ["gripper"]
    return {
        "observation.images.body": {"dtype": "image", "shape": shape, "names": ["height", "width", "channels"]},
        "observation.images.wrist": {"dtype": "image", "shape": shape, "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (8,), "names": names},
        "action": {"dtype": "float32", "shape": (8,), "names": names},
    }


def record_demonstrations(out_dir: Path, cfg: DemoConfig, on_episode=None) -> dict:
    """Write `cfg.episodes` expert episodes to a new LeRobotDataset at `out_dir`; returns a summary."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from qgf_core.errors import QGFError
    from qgf_core.sim.configuration_sim import TASK

    out_dir = Path(out_dir)
    if out_dir.exists():
        raise QGFError(f"{out_dir} already exists; pass a new --demos directory or delete it.")
    dataset = LeRobotDataset.create(
        repo_id=f"local/{out_dir.name}", fps=FPS, features=demo_features(cfg.image_size), root=out_dir,
        robot_type="qgf_sim_arm7", use_videos=False,
    )
    seeds = [cfg.seed + i for i in range(cfg.episodes)]
    jobs = [(asdict(cfg), s) for s in seeds]
    kept, failed, steps = 0, 0, 0
    ctx = mp.get_context("spawn")
    pool = ctx.Pool(cfg.workers) if cfg.workers > 1 else None
    try:
        results = pool.imap(run_expert_episode, jobs) if pool else map(run_expert_episode, jobs)
        for ep in results:
            ok = ep["outcome"] == "success"
            failed += not ok
            if ok or cfg.keep_failed:
                for t in range(len(ep["action"])):
                    dataset.add_frame({
                        "observation.images.body": ep["body"][t],
                        "observation.images.wrist": ep["wrist"][t],
                        "observation.state": ep["state"][t],
                        "action": ep["action"][t],
                        "task": TASK,
                    })
                dataset.save_episode()
                kept += 1
                steps += len(ep["action"])
            if on_episode:
                on_episode(ep["seed"], ep["outcome"], len(ep["action"]))
    finally:
        if pool:
            pool.close()
            pool.join()
        dataset.finalize()
    return {"episodes_kept": kept, "expert_failures": failed, "frames": steps, "seeds": [seeds[0], seeds[-1]]}
