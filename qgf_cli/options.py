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
