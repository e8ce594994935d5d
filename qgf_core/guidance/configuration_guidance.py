"""Configuration of the QGF guided sampler (paper: "Q-Guided Reverse-Time Flow").

The defaults are the paper's deployed configuration: one critic member, beta = 2, gradient clipped to
norm 1.0 over the whole chunk, every flow step guided, no gate, no best-of-N. Everything else is
beyond the paper and off by default.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from qgf_core.errors import QGFError

AGGREGATIONS = ("mean", "mean_minus_std")


@dataclass
class GuidanceConfig:
    """How the critic steers SmolVLA's velocity: v_guided = v_t - m * clip(grad Q(s, z, a_hat)) / beta."""

    enabled: bool = True  # False: exactly the unguided SmolVLA output (the critic only scores the chunk)
    beta: float = 2.0  # guidance temperature; smaller is stronger; float("inf") disables the correction
    clip_norm: float | None = 1.0  # max L2 norm of the gradient per sample over the whole chunk; None: no clip
    last_k_steps: int | None = None  # guide only the last k of the num_steps Euler steps; None: all steps
    ensemble_aggregation: str = "mean"  # how K critic members combine: "mean" or "mean_minus_std"
    ensemble_std_k: float = 1.0  # k in mean - k * std (population std over members)
    gate: bool = False  # scale each step by m = max(gate_m_min, exp(-gate_alpha * sigma_Q)) (needs K > 1)
    gate_alpha: float = 1.0  # alpha of the disagreement gate
    gate_m_min: float = 0.1  # lower bound m_min of the gate
    best_of_n: int = 1  # sample N chunks per observation in one batched pass, return the critic's best
    best_of_n_guided: bool = True  # the N candidates are guided (True) or plain SmolVLA samples (False: V-GPS)
    diagnose_unguided: bool = True  # also sample the unguided chunk from the same noise, in the same batch, for q_unguided

    def __post_init__(self) -> None:
        if self.clip_norm is not None and (self.clip_norm == 0 or self.clip_norm == float("inf")):
            self.clip_norm = None  # 0 or inf on the command line: no clipping
        if not (self.beta > 0):  # also refuses NaN
            raise QGFError(f"Guidance beta must be > 0 (got {self.beta}); use inf to disable guidance.")
        if self.clip_norm is not None and not (self.clip_norm > 0):
            raise QGFError(f"Guidance clip_norm must be > 0, or 0 for no clipping (got {self.clip_norm}).")
        if self.last_k_steps is not None and self.last_k_steps < 1:
            raise QGFError(f"Guidance last_k_steps must be >= 1 or None (got {self.last_k_steps}).")
        if self.ensemble_aggregation not in AGGREGATIONS:
            raise QGFError(
                f"Guidance ensemble_aggregation must be one of {', '.join(AGGREGATIONS)} (got {self.ensemble_aggregation!r})."
            )
        if self.best_of_n < 1:
            raise QGFError(f"Guidance best_of_n must be >= 1 (got {self.best_of_n}).")
        if not (0.0 <= self.gate_m_min <= 1.0):
            raise QGFError(f"Guidance gate_m_min must be in [0, 1] (got {self.gate_m_min}).")
        if not (self.ensemble_std_k >= 0):  # also refuses NaN
            raise QGFError(f"Guidance ensemble_std_k must be >= 0 (got {self.ensemble_std_k}).")
        if not (self.gate_alpha >= 0):  # also refuses NaN
            raise QGFError(f"Guidance gate_alpha must be >= 0 (got {self.gate_alpha}).")

    @property
    def corrects_velocity(self) -> bool:
        """True when the gradient correction is applied (enabled and finite beta)."""
        return self.enabled and math.isfinite(self.beta)

    @property
    def selects(self) -> bool:
        """True when best-of-N selection runs."""
        return self.enabled and self.best_of_n > 1

    def condition_tag(self) -> str:
        """The default `--condition` of sessions guided this way, distinct per kind of guidance.

        `qgf report` groups episodes by condition, so plain QGF, guided best-of-N and unguided
        re-ranking must never share a tag: qgf-beta2, qgf-beta2-best-of-64, best-of-64-rerank.
        """
        guided = f"qgf-beta{self.beta:g}" + ("-gated" if self.gate else "")
        if self.best_of_n == 1:
            return guided
        if not self.best_of_n_guided or not self.corrects_velocity:
            return f"best-of-{self.best_of_n}-rerank"
        return f"{guided}-best-of-{self.best_of_n}"

    def to_dict(self) -> dict:
        """JSON-friendly form (inf beta as the string "inf"), as sessions and critics record it."""
        d = asdict(self)
        if not math.isfinite(d["beta"]):
            d["beta"] = "inf"
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "GuidanceConfig":
        d = dict(d)
        if isinstance(d.get("beta"), str):
            d["beta"] = float(d["beta"])
        return cls(**d)


def candidates_per_observation(guidance: "GuidanceConfig | None", has_critic: bool) -> int:
    """Noise rows sampled per observation: best_of_n when a critic selects among candidates, else 1.

    The one place this is decided; the sampler, the recorder and the server all ask here.
    """
    return guidance.best_of_n if (guidance is not None and has_critic and guidance.selects) else 1
