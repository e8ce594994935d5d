"""Configurations of the critic Q(s, z, a), its value model V(s, z) and IQL training.

Plain dataclasses (no torch), so `config.json` can be written and read without heavy imports. The
defaults are the paper's values ("Visual Critic and IQL Training").
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields


@dataclass
class CriticConfig:
    """Architecture of the chunk critic Q(s, z, a) and of the value model V(s, z) (same family)."""

    dim_model: int = 256  # Transformer width; state, visual and action tokens are projected to it
    n_layers: int = 3  # encoder layers
    n_heads: int = 4  # attention heads per layer
    dim_feedforward: int = 1024  # hidden width of each layer's MLP (4 x dim_model)
    dropout: float = 0.1  # dropout inside the encoder during training; off at deployment (eval())
    norm_first: bool = True  # pre-LayerNorm encoder layers (stable without warm-up)
    token_norm: bool = True  # LayerNorm on visual tokens before projection: connector outputs are unscaled

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "CriticConfig":
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in known})


@dataclass
class IQLConfig:
    """Offline IQL training of one critic member (Kostrikov et al.; the paper's settings as defaults)."""

    expectile: float = 0.7  # tau of the expectile loss: w(delta) = expectile if delta > 0 else 1 - expectile
    discount: float = 0.99  # gamma in y = r + gamma (1 - d) V(s', z'), once per chunk transition
    polyak: float = 0.005  # target critic update: Qbar <- (1 - polyak) Qbar + polyak Q, once per step
    lr: float = 3e-4  # AdamW learning rate for both Q and V
    weight_decay: float = 0.01  # AdamW weight decay (torch's default)
    batch_size: int = 16  # chunk transitions per step and per process
    grad_clip: float = 10.0  # max gradient norm, applied to Q and V separately
    epochs: int = 20  # passes over the training split; the epoch with the lowest validation TD loss is kept
    members: int = 1  # K independently seeded critics (each with its own V), deployed as one K-headed critic
    seed: int = 0  # member k uses seed + k for its initialisation and data order; dropout draws from torch's RNG seeded with seed
    num_workers: int = 0  # DataLoader worker processes reading the chunk store

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "IQLConfig":
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in known})
