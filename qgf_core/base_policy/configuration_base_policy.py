"""Configuration of the shipped base policy: its demonstrations, model size and training schedule."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class DemoConfig:
    episodes: int = 15  # scripted-expert demonstrations (15 gives the shipped, imperfect policy; 20 gave 67.5%)
    seed: int = 10_000  # first episode seed (evaluation seeds start elsewhere, see `qgf record --seed`)
    workers: int = 2  # simulator processes recording in parallel
    image_size: int = 64  # camera resolution (the policy's VLM image size)
    bottle_jitter_m: float | None = None  # nominal bottle placement variation (None: the simulator default)
    box_jitter_m: float | None = None  # nominal box placement variation (None: the simulator default)
    keep_failed: bool = False  # keep the rare expert failures as demonstrations (default: drop them)


@dataclass
class ModelConfig:
    image_size: int = 64  # VLM image size (must equal the camera resolution)
    patch_size: int = 16  # vision patch size: (64/16)^2 = 16 visual tokens per camera
    text_hidden: int = 64  # VLM text width (the token width D of z)
    text_layers: int = 4  # VLM text layers
    vision_hidden: int = 32  # vision encoder width
    vision_layers: int = 2  # vision encoder layers


@dataclass
class TrainConfig:
    steps: int = 3_000  # optimizer steps
    batch_size: int = 32  # demonstrations windows per step
    lr: float = 7e-4  # peak AdamW learning rate
    warmup_steps: int = 300  # linear warm-up, then cosine decay to 5% of lr
    grad_clip_norm: float = 10.0  # gradient-norm clipping (lerobot's SmolVLA default)
    weight_decay: float = 1e-10  # AdamW weight decay (lerobot's SmolVLA default)
    std_floor: float = 1e-2  # lower clamp of state/action std (a nearly constant joint would explode)
    seed: int = 0  # torch seed for init, data order and flow noise
    num_workers: int = 0  # DataLoader workers (0: in-process; the two cores are busy with the model)
    log_every: int = 50  # steps between progress-bar loss updates
    threads: int = 2  # torch CPU threads (use 1 when something else shares the two cores)


@dataclass
class BasePolicyConfig:
    demos: DemoConfig = field(default_factory=DemoConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
