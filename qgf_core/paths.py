"""Where things live under the data directory (`./data` by default, `QGF_DATA_DIR` or `--data-dir`).

    data/raw/<name>/        one LeRobotDataset per recording session (+ qgf_session.json, qgf_labels.json)
    data/chunks.h5          aligned chunks, frames and visual tokens
    data/critics/<name>/    deployable critics (model.safetensors + config.json + curves)
    data/runs/<name>/       resumable training state (value model, optimizer); not deployed
    data/serve/             per-chunk serving logs (JSONL)
"""

from __future__ import annotations

import os
from pathlib import Path

from qgf_core.errors import QGFError

DATA_DIR_ENV = "QGF_DATA_DIR"


def data_dir(override: str | os.PathLike | None = None) -> Path:
    """The data directory: explicit override, else $QGF_DATA_DIR, else ./data."""
    if override is not None:
        return Path(override)
    return Path(os.environ.get(DATA_DIR_ENV, "data"))


def raw_dir(root: str | os.PathLike | None = None) -> Path:
    return data_dir(root) / "raw"


def chunks_path(root: str | os.PathLike | None = None) -> Path:
    return data_dir(root) / "chunks.h5"


def critics_dir(root: str | os.PathLike | None = None) -> Path:
    return data_dir(root) / "critics"


def runs_dir(root: str | os.PathLike | None = None) -> Path:
    return data_dir(root) / "runs"


def serve_dir(root: str | os.PathLike | None = None) -> Path:
    return data_dir(root) / "serve"


def critic_is_finished(critic_dir: str | os.PathLike) -> bool:
    """True when config.json exists and does not say `"finished": false` (critics written before the
    flag existed count as finished); an unreadable config is not finished."""
    import json

    try:
        return json.loads((Path(critic_dir) / "config.json").read_text()).get("finished", True) is not False
    except (OSError, ValueError):
        return False


def newest_critic(root: str | os.PathLike | None = None) -> Path:
    """The most recently written *finished* critic under data/critics/ (by its config.json mtime).

    A critic whose training is still running (or was killed) has `"finished": false` in its
    config.json and is never picked; critics written before that flag existed count as finished.
    """
    base = critics_dir(root)
    found = sorted(
        (p for p in base.glob("*/config.json") if (p.parent / "model.safetensors").exists() and critic_is_finished(p.parent)),
        key=lambda p: p.stat().st_mtime,
    )
    if not found:
        raise QGFError(f"No finished critic found under {base}/; train one with `qgf train` (or finish one with `qgf train --resume --name NAME`) or pass --critic PATH.")
    return found[-1].parent


SHIPPED_CRITIC = "shipped"
"""`--critic shipped`: the critic that ships with the package for the shipped base policy (see docs/results.md)."""


def shipped_critic_dir() -> Path:
    """qgf_core/assets/critic: trained by scripts/campaign.sh on the built-in simulator (provenance.json says how)."""
    return Path(__file__).resolve().parent / "assets" / "critic"


def resolve_critic(spec: str | None, root: str | os.PathLike | None = None, *, say=None) -> Path | None:
    """`None` -> None; `latest` -> newest finished critic under data/critics/ (the shipped critic when there
    is none yet, said through `say`); `shipped` -> the shipped critic; anything else -> that directory."""
    if spec is None:
        return None
    if spec == SHIPPED_CRITIC:
        if not (shipped_critic_dir() / "config.json").exists():
            raise QGFError(f"This install has no shipped critic ({shipped_critic_dir()}); train one with `qgf train`.")
        return shipped_critic_dir()
    if spec == "latest":
        try:
            return newest_critic(root)
        except QGFError:
            if not (shipped_critic_dir() / "config.json").exists():
                raise
            if say is not None:
                say(f"No critic under {critics_dir(root)}/ yet; using the shipped critic ({shipped_critic_dir()}).")
            return shipped_critic_dir()
    path = Path(spec)
    if not (path / "config.json").exists():
        raise QGFError(f"Critic directory {path} has no config.json; pass a directory written by `qgf train`.")
    return path
