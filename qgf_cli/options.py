"""Shared `Annotated` option aliases, so every command spells the same option the same way."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

DataDirOpt = Annotated[
    Optional[Path],
    typer.Option("--data-dir", help="Data directory (default: $QGF_DATA_DIR or ./data).", show_default=False),
]
DeviceOpt = Annotated[str, typer.Option("--device", help="Torch device: auto, cpu, cuda, cuda:1, mps.")]
SeedOpt = Annotated[int, typer.Option("--seed", help="Random seed; the same seed gives the same result.")]
PolicyOpt = Annotated[
    Optional[str],
    typer.Option("--policy", help="SmolVLA checkpoint directory or hub id (default: the shipped simulator policy).", show_default=False),
]
CriticOpt = Annotated[
    Optional[str],
    typer.Option("--critic", help="Critic directory from `qgf train`, or `latest` for the newest under data/critics/.", show_default=False),
]
BetaOpt = Annotated[float, typer.Option("--beta", help="Guidance strength: v_guided = v - clip(g)/beta (smaller is stronger; inf disables).")]
RecordedPolicyOpt = Annotated[
    Optional[str],
    typer.Option("--policy", help="SmolVLA checkpoint directory or hub id (default: the policy recorded with the data).", show_default=False),
]


# --------------------------------------------------------------------------- the guidance option group
# Declared once, shared by `qgf record` and `qgf serve`: `@guidance_options` adds these options to a
# command and hands it one `guidance: GuidanceConfig`. Defaults come from the dataclass itself and
# validation happens there too, so the CLI repeats neither.

def _guidance_defaults():
    from qgf_core.guidance.configuration_guidance import GuidanceConfig  # plain dataclass, no torch

    return GuidanceConfig()


_G = _guidance_defaults()
GUIDANCE_OPTIONS: dict[str, tuple[type, typer.models.OptionInfo]] = {
    "beta": (Optional[float], typer.Option("--beta", help="Guidance strength: v_guided = v - clip(g)/beta (smaller is stronger; inf disables). Default: the critic's own, measured and stored in its config.json (guidance.beta; the shipped critic's is 0.125), else the paper's 2.", show_default=False)),
    "clip_norm": (float, typer.Option("--clip-norm", help="Clip the critic gradient to this L2 norm per chunk (0: no clipping).")),
    "last_k_steps": (Optional[int], typer.Option("--last-k-steps", help="Guide only the last K of the flow steps (default: all).", show_default=False)),
    "ensemble": (str, typer.Option("--ensemble", help="How critic ensemble members combine: mean or mean_minus_std.")),
    "ensemble_std_k": (float, typer.Option("--ensemble-std-k", help="k in mean - k*std for --ensemble mean_minus_std.")),
    "gate": (bool, typer.Option("--gate/--no-gate", help="Scale guidance by exp(-alpha * ensemble std), at least m_min (needs K > 1).")),
    "gate_alpha": (float, typer.Option("--gate-alpha", help="alpha of the disagreement gate.")),
    "gate_m_min": (float, typer.Option("--gate-m-min", help="Lower bound m_min of the disagreement gate.")),
    "best_of_n": (int, typer.Option("--best-of-n", help="Sample N chunks per observation and keep the critic's best (1: off).")),
    "best_of_n_unguided": (bool, typer.Option("--best-of-n-unguided", help="Best-of-N over plain SmolVLA samples (V-GPS style re-ranking) instead of guided ones.")),
    "diagnose_unguided": (bool, typer.Option("--diagnose-unguided/--no-diagnose-unguided", help="Also score the unguided chunk from the same noise (Q before guidance).")),
}
_GUIDANCE_DEFAULTS = {
    "beta": None, "clip_norm": _G.clip_norm if _G.clip_norm is not None else 0.0, "last_k_steps": _G.last_k_steps,
    "ensemble": _G.ensemble_aggregation, "ensemble_std_k": _G.ensemble_std_k, "gate": _G.gate, "gate_alpha": _G.gate_alpha,
    "gate_m_min": _G.gate_m_min, "best_of_n": _G.best_of_n, "best_of_n_unguided": not _G.best_of_n_guided,
    "diagnose_unguided": _G.diagnose_unguided,
}


def guidance_from_options(values: dict):
    """The option values -> one validated GuidanceConfig (its __post_init__ gives the one-sentence errors)."""
    from qgf_core.guidance.configuration_guidance import GuidanceConfig

    config = GuidanceConfig(
        beta=values["beta"] if values["beta"] is not None else GuidanceConfig.beta, clip_norm=values["clip_norm"], last_k_steps=values["last_k_steps"],
        ensemble_aggregation=values["ensemble"], ensemble_std_k=values["ensemble_std_k"], gate=values["gate"],
        gate_alpha=values["gate_alpha"], gate_m_min=values["gate_m_min"], best_of_n=values["best_of_n"],
        best_of_n_guided=not values["best_of_n_unguided"], diagnose_unguided=values["diagnose_unguided"],
    )
    # Not a field (sessions store the config): whether --beta was typed, so the critic's own default may apply.
    config.beta_given = values["beta"] is not None
    return config


def guidance_options(func):
    """Add the guidance option group to a typer command whose function takes `guidance: GuidanceConfig`."""
    import functools
    import inspect
    import typing

    sig = inspect.signature(func)
    hints = typing.get_type_hints(func, include_extras=True, localns={"GuidanceConfig": object})
    # Resolved annotations: typer reads a __signature__ as is (it does not evaluate string annotations there).
    kept = [p.replace(annotation=hints.get(p.name, p.annotation)) for p in sig.parameters.values() if p.name != "guidance"]
    added = [
        inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=_GUIDANCE_DEFAULTS[name], annotation=Annotated[kind, info])
        for name, (kind, info) in GUIDANCE_OPTIONS.items()
    ]

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        values = {name: kwargs.pop(name) for name in GUIDANCE_OPTIONS}
        return func(*args, guidance=guidance_from_options(values), **kwargs)

    wrapper.__signature__ = sig.replace(parameters=[*kept, *added])
    wrapper.__annotations__ = {k: v for k, v in func.__annotations__.items() if k != "guidance"}
    return wrapper
