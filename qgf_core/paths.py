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


def check_critic_weights(directory: Path) -> Path:
    """Refuse, in one sentence, a critic whose model.safetensors is missing, truncated or corrupt (only its
    header is read), so `record` and `serve` say so before they load a policy; returns `directory`."""
    weights = Path(directory) / "model.safetensors"
    if not weights.is_file():
        raise QGFError(f"Critic {directory} has no model.safetensors; pass a directory written by `qgf train`.")
    try:
        from safetensors import safe_open

        with safe_open(str(weights), framework="numpy"):
            pass
    except Exception as exc:  # noqa: BLE001 - safetensors' own error type, OSError, ...: all say the file is bad
        reason = str(exc).strip().splitlines()[0].rstrip(".") if str(exc).strip() else type(exc).__name__
        raise QGFError(f"{weights} is not a readable safetensors file ({reason}): it is truncated or corrupt; "
                       "re-run `qgf train` for it or pass another --critic.") from None
    return directory


def resolve_critic(spec: str | None, root: str | os.PathLike | None = None, *, say=None) -> Path | None:
    """`None` -> None; `latest` -> newest finished critic under data/critics/ (the shipped critic when there
    is none yet, said through `say`); `shipped` -> the shipped critic; anything else -> that directory.
    Its weights' header is checked (`check_critic_weights`)."""
    found = _resolve_critic(spec, root, say=say)
    return None if found is None else check_critic_weights(found)


def _resolve_critic(spec: str | None, root: str | os.PathLike | None = None, *, say=None) -> Path | None:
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
