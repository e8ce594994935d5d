"""Train the small base SmolVLA on expert demonstrations with lerobot's own flow-matching loss.

The loop is plain on purpose: lerobot's preprocessor normalizes and tokenizes the batch exactly as at
inference, `SmolVLAPolicy.forward` computes lerobot's loss, AdamW with warm-up + cosine decay.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict
from pathlib import Path

from qgf_core.base_policy.configuration_base_policy import ModelConfig, TrainConfig

CHUNK = 50


def demo_stats(dataset, std_floor: float) -> dict:
    """State/action mean and std from the demonstrations, std clamped from below (see the probe notes)."""
    import numpy as np

    stats = {}
    for key in ("observation.state", "action"):
        s = dataset.meta.stats[key]
        std = np.maximum(np.asarray(s["std"], dtype=np.float32), std_floor)
        stats[key] = {"mean": np.asarray(s["mean"], dtype=np.float32), "std": std,
                      "min": np.asarray(s["min"], dtype=np.float32), "max": np.asarray(s["max"], dtype=np.float32)}
    return stats


def lr_at(step: int, cfg: TrainConfig) -> float:
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    progress = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return cfg.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(1.0, progress))))


def train_base_policy(demos_dir: Path, out_dir: Path, model_cfg: ModelConfig, cfg: TrainConfig,
                      provenance: dict | None = None, on_step=None) -> dict:
    """Train and save a SmolVLA checkpoint at `out_dir`; returns a summary (also written to qgf_base_policy.json)."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from qgf_core.policy import make_tiny_smolvla, save_policy

    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    demos_dir = Path(demos_dir)
    meta_fps = 15
    dataset = LeRobotDataset(f"local/{demos_dir.name}", root=demos_dir,
                             delta_timestamps={"action": [i / meta_fps for i in range(CHUNK)]})
    stats = demo_stats(dataset, cfg.std_floor)
    policy, preprocessor, postprocessor = make_tiny_smolvla(
        image_size=model_cfg.image_size, patch_size=model_cfg.patch_size,
        text_hidden=model_cfg.text_hidden, text_layers=model_cfg.text_layers,
        vision_hidden=model_cfg.vision_hidden, vision_layers=model_cfg.vision_layers,
        dataset_stats=stats, seed=cfg.seed,
    )
    params = [p for p in policy.parameters() if p.requires_grad]
    n_params = sum(p.numel() for p in policy.parameters())
    optimizer = torch.optim.AdamW(params, lr=cfg.lr, betas=(0.9, 0.95), weight_decay=cfg.weight_decay)
    generator = torch.Generator().manual_seed(cfg.seed)
    loader = torch.utils.data.DataLoader(dataset, batch_size=cfg.batch_size, shuffle=True, drop_last=True,
                                         generator=generator, num_workers=cfg.num_workers)
    policy.train()
    step, t0, losses, curve = 0, time.time(), [], []
    while step < cfg.steps:
        for batch in loader:
            if step >= cfg.steps:
                break
            for group in optimizer.param_groups:
                group["lr"] = lr_at(step, cfg)
            batch = preprocessor(batch)
            loss, _ = policy.forward(batch)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip_norm)
            optimizer.step()
            losses.append(loss.item())
            step += 1
            if step % cfg.log_every == 0 or step == cfg.steps:
                mean = sum(losses[-cfg.log_every:]) / len(losses[-cfg.log_every:])
                curve.append({"step": step, "loss": mean, "lr": lr_at(step - 1, cfg), "elapsed_s": time.time() - t0})
                if on_step:
                    on_step(step, mean)
    policy.eval()
    save_policy(policy, preprocessor, postprocessor, out_dir)
    summary = {
        "parameters": n_params,
        "train_seconds": round(time.time() - t0, 1),
        "final_loss": curve[-1]["loss"] if curve else None,
        "demos": {"dir_name": demos_dir.name, "episodes": dataset.meta.total_episodes, "frames": dataset.meta.total_frames},
        "model": asdict(model_cfg),
        "train": asdict(cfg),
        "curve": curve,
        **(provenance or {}),
    }
    (Path(out_dir) / "qgf_base_policy.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
