"""Configurations of the critic Q(s, z, a), its value model V(s, z) and IQL training.

Plain dataclasses (no torch), so `config.json` can be written and read without heavy imports.
`PRESETS` holds named configurations: "paper" is the paper's ("Visual Critic and IQL Training")
exactly; "sim" is the default, chosen by measurement on the built-in simulator (docs/results.md):

| field        | paper              | sim (default)           | why it differs (measured: docs/results.md)          |
|--------------|--------------------|-------------------------|-----------------------------------------------------|
| architecture | Transformer 3x256  | MLP 2x256, z per token  | 300-1000 examples/s on 2 CPU cores vs ~56 for 2x128  |
|              |                    | projected to 16         | Transformer; tiny 32x64 tokens                       |
| head init    | random (offset)    | zero (Q0 = 0)           | a random head starts every Q at a shared offset      |
| target       | IQL (bootstrapped) | Monte-Carlo return      | same data: calibration 0.0001 vs 0.022 on terminal  |
|              |                    |                         | failures, 1.7x the action spread, same AUROC         |
| budget       | 20 epochs          | 3000 steps of 64        | an offset / reward signal needs steps, not epochs    |
| selection    | val TD loss        | val return loss         | TD loss is nearly blind to a shared offset           |

With the contrast loss on large scene-repeat data the validation return loss goes flat and noisy, and
`select_by="last"` (the shipped critic's setting) ranked chunks better on held-out scenes (fourth pass).
`lr_schedule="cosine"` anneals the rate to 0 over the budget so that the last checkpoint has settled: on
8,194 critic episodes it kept mean Q on the mean return (one constant-rate seed ended 0.07 above it) and
ranked the same (fifth pass); the preset keeps the paper's constant rate.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

from qgf_core.errors import QGFError

ARCHITECTURES = ("transformer", "mlp")
TARGETS = ("iql", "mc")
SELECTIONS = ("td", "return", "last")
LR_SCHEDULES = ("constant", "cosine")


@dataclass
class CriticConfig:
    """Architecture of the chunk critic Q(s, z, a) and of the value model V(s, z) (same family)."""

    arch: str = "transformer"  # "transformer" (the paper's) or "mlp" (state + per-token projected z + flat chunk)
    dim_model: int = 256  # Transformer width / MLP hidden width; state, visual and action inputs are projected to it
    n_layers: int = 3  # encoder layers
    n_heads: int = 4  # attention heads per layer
    dim_feedforward: int = 1024  # hidden width of each layer's MLP (4 x dim_model)
    dropout: float = 0.1  # dropout inside the encoder during training; off at deployment (eval())
    norm_first: bool = True  # pre-LayerNorm encoder layers (stable without warm-up)
    token_norm: bool = True  # LayerNorm on visual tokens before projection: connector outputs are unscaled
    token_proj_dim: int = 16  # MLP only: each visual token is projected to this many features, then flattened
    zero_init_head: bool = False  # start the output head at zero, so Q0 = 0 for every input (no inherited offset)

    def __post_init__(self) -> None:
        if self.arch not in ARCHITECTURES:
            raise QGFError(f"Critic arch must be one of {', '.join(ARCHITECTURES)} (got {self.arch!r}).")
        if self.arch == "transformer" and self.dim_model % self.n_heads:
            raise QGFError(f"--heads {self.n_heads} does not divide --dim-model {self.dim_model}; pick a width that is a multiple of the heads.")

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
    lr_schedule: str = "constant"  # "constant" (the paper) or "cosine": annealed to 0 over the step budget, so the last checkpoint is a settled one
    weight_decay: float = 0.01  # AdamW weight decay (torch's default)
    batch_size: int = 16  # chunk transitions per step and per process
    grad_clip: float = 10.0  # max gradient norm, applied to Q and V separately
    epochs: int = 20  # passes over the training split (ignored when `steps` is set)
    steps: int | None = None  # training budget in optimizer steps per member (overrides epochs); None: epochs
    eval_every: int | None = None  # with `steps`: validate (and maybe keep) every this many steps; None: steps // 20
    target: str = "iql"  # "iql": bootstrapped IQL TD target (the paper); "mc": Monte-Carlo return of the episode
    select_by: str = "td"  # keep the checkpoint with the lowest validation "td" loss (paper) or "return" loss (MSE to the realized return), or the "last" one
    contrast_weight: float = 0.0  # weight of the same-observation contrast loss (mc target): chunks drawn from one observation, ranked by their returns
    contrast_pairs: int = 32  # same-observation chunk pairs per step for that loss
    members: int = 1  # K independently seeded critics (each with its own V), deployed as one K-headed critic
    seed: int = 0  # member k uses seed + k for its initialisation and data order; dropout draws from torch's RNG seeded with seed
    num_workers: int = 0  # DataLoader worker processes reading the chunk store
    init_from: str | None = None  # a deployed critic whose weights start every member (the loop: round k+1 from round k); None: random

    def __post_init__(self) -> None:
        if self.target not in TARGETS:
            raise QGFError(f"Critic target must be one of {', '.join(TARGETS)} (got {self.target!r}).")
        if self.select_by not in SELECTIONS:
            raise QGFError(f"Checkpoint selection must be one of {', '.join(SELECTIONS)} (got {self.select_by!r}).")
        if self.lr_schedule not in LR_SCHEDULES:
            raise QGFError(f"Learning-rate schedule must be one of {', '.join(LR_SCHEDULES)} (got {self.lr_schedule!r}).")
        if self.steps is not None and self.steps < 1:
            raise QGFError(f"--steps must be at least 1 (got {self.steps}).")
        if self.eval_every is not None and self.eval_every < 1:
            raise QGFError(f"--eval-every must be at least 1 (got {self.eval_every}).")
        if not self.contrast_weight >= 0:
            raise QGFError(f"--contrast-weight must be zero or positive (got {self.contrast_weight}).")
        if self.contrast_weight > 0 and self.target != "mc":
            raise QGFError("--contrast-weight needs --target mc: it compares realized returns of chunks from one observation.")
        if self.contrast_pairs < 1:
            raise QGFError(f"--contrast-pairs must be at least 1 (got {self.contrast_pairs}).")
        if self.epochs < 1:
            raise QGFError(f"--epochs must be at least 1 (got {self.epochs}).")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "IQLConfig":
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in known})


PRESETS: dict[str, tuple[CriticConfig, IQLConfig]] = {
    # The paper's configuration, unchanged.
    "paper": (CriticConfig(), IQLConfig()),
    # Chosen by measurement on the built-in simulator (see the module docstring and docs/results.md).
    "sim": (
        CriticConfig(arch="mlp", dim_model=256, n_layers=2, dropout=0.1, zero_init_head=True),
        IQLConfig(steps=3000, batch_size=64, target="mc", select_by="return"),
    ),
}
DEFAULT_PRESET = "sim"


def preset(name: str) -> tuple[CriticConfig, IQLConfig]:
    """Fresh copies of a named (critic, training) configuration."""
    if name not in PRESETS:
        raise QGFError(f"Unknown critic preset {name!r}; choose one of {', '.join(PRESETS)}.")
    critic, train = PRESETS[name]
    return CriticConfig.from_dict(critic.to_dict()), IQLConfig.from_dict(train.to_dict())
