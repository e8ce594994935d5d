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


class DemoWindows:
    """(observation, next 50 actions) training windows, decoded once into memory.

    Same items as `LeRobotDataset(..., delta_timestamps={"action": [i/fps for i in range(50)]})`
    (the last action repeated past the episode end, `action_is_pad` set there), but decoding every
    image per item costs about 0.1 s on this CPU, which would dominate a 0.15 s training step.
    """

    def __init__(self, dataset, chunk: int = CHUNK):
        import torch

        cols = dataset.hf_dataset.with_format("torch")[:]
        self.images = {k: cols[k] for k in cols if k.startswith("observation.images.")}  # uint8 (N,3,H,W)
        self.state, self.action = cols["observation.state"], cols["action"]
        episode = cols["episode_index"]
        n = len(episode)
        # last frame of each frame's episode, so windows never cross into the next episode
        ends = torch.zeros(n, dtype=torch.long)
        for e in torch.unique(episode):
            idx = torch.nonzero(episode == e).flatten()
            ends[idx] = idx.max()
        offsets = torch.arange(chunk)
        raw = torch.arange(n)[:, None] + offsets[None, :]
        self.window = torch.minimum(raw, ends[:, None])  # (N, chunk) frame indices, clamped at episode end
        self.is_pad = raw > ends[:, None]
        from qgf_core.sim.configuration_sim import TASK

        self.task = TASK  # the demonstrations have one task

    def __len__(self) -> int:
        return len(self.state)

    def __getitem__(self, i: int) -> dict:
        item = {k: v[i].float() / 255.0 for k, v in self.images.items()}
        item["observation.state"] = self.state[i]
        item["action"] = self.action[self.window[i]]
        item["action_is_pad"] = self.is_pad[i]
        item["task"] = self.task
        return item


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

    from qgf_core.policy.tiny import make_tiny_smolvla, save_policy

    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    demos_dir = Path(demos_dir)
    dataset = LeRobotDataset(f"local/{demos_dir.name}", root=demos_dir)
    windows = DemoWindows(dataset)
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
    loader = torch.utils.data.DataLoader(windows, batch_size=cfg.batch_size, shuffle=True, drop_last=True,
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
