"""The deployed critic directory (docs/architecture.md, "A critic"): save, load, identify.

    model.safetensors   the K critic members as `members.<k>.*` (no value model, no target critic)
    config.json         architecture, dimensions, token form, policy, chunk file, selected epoch, ...

`load_critic` returns a `ChunkCritic` (output (B,)) when K = 1 and a `CriticEnsemble` (output (B, K))
when K > 1, in eval mode with requires_grad False on every parameter, and with the loaded config.json
as the attribute `qgf_config` (a dict) and the directory as `qgf_dir`.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from datetime import datetime, timezone
from pathlib import Path

from qgf_core import __version__
from qgf_core.critic.configuration_critic import CriticConfig
from qgf_core.errors import IncompatibleCritic, QGFError
from qgf_core.files import read_versioned_json

FORMAT, VERSION = "qgf-critic", 1
WEIGHTS, CONFIG = "model.safetensors", "config.json"


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        from qgf_core.files import publish

        publish(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    _atomic_write_bytes(Path(path), text.encode())


def file_sha256(path: str | os.PathLike, block: int = 1 << 22) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(block):
            digest.update(chunk)
    return digest.hexdigest()


def save_critic(
    directory: str | os.PathLike,
    critic,
    *,
    state_dim: int,
    action_dim: int,
    chunk_size: int,
    token_shape: tuple[int, int],
    token_form: str,
    policy: dict,
    chunk_file: str,
    chunk_file_sha: str,
    selected_epoch: int,
    val_td_loss: float,
    train: dict,
    extra: dict | None = None,
) -> Path:
    """Write `critic` (a ChunkCritic or CriticEnsemble) and its config.json; weights first, each atomically."""
    from safetensors.torch import save

    from qgf_core.critic.modeling_critic import ChunkCritic, CriticEnsemble

    ensemble = critic if isinstance(critic, CriticEnsemble) else CriticEnsemble([critic])
    first: ChunkCritic = ensemble.members[0]
    tensors = {k: v.detach().cpu().contiguous() for k, v in ensemble.state_dict().items()}
    directory = Path(directory)
    _atomic_write_bytes(directory / WEIGHTS, save(tensors))
    config = {
        "format": FORMAT,
        "version": VERSION,
        "architecture": first.config.to_dict(),
        "members": ensemble.num_members,
        "state_dim": int(state_dim),
        "action_dim": int(action_dim),
        "chunk_size": int(chunk_size),
        "token_shape": [int(token_shape[0]), int(token_shape[1])],
        "token_form": token_form,
        "policy": policy,
        "chunk_file": str(chunk_file),
        "chunk_file_sha": chunk_file_sha,
        "selected_epoch": int(selected_epoch),
        "val_td_loss": float(val_td_loss),
        "train": train,
        "created_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "qgf_version": __version__,
        **(extra or {}),
    }
    atomic_write_text(directory / CONFIG, json.dumps(config, indent=2) + "\n")
    return directory


def read_critic_config(directory: str | os.PathLike) -> dict:
    directory = Path(directory)
    if not (directory / CONFIG).exists() or not (directory / WEIGHTS).exists():
        raise QGFError(f"{directory} is not a critic directory (needs {CONFIG} and {WEIGHTS}); pass a directory written by `qgf train`.")
    return read_versioned_json(directory / CONFIG, FORMAT, VERSION, fix="re-train the critic with this qgf's `qgf train`")


def _fingerprint(policy) -> str | None:
    if policy is None:
        return None
    if isinstance(policy, str):
        return policy
    return policy.get("fingerprint")


def check_compatible(config: dict, directory, policy=None, token_form: str | None = None) -> None:
    """Raise IncompatibleCritic when the critic belongs to another policy or token form than the one in use."""
    wanted = _fingerprint(policy)
    trained = (config.get("policy") or {}).get("fingerprint")
    if wanted is not None and wanted != trained:
        name = policy.get("name") if isinstance(policy, dict) else wanted
        raise IncompatibleCritic(
            f"Critic {directory} was trained for policy {config['policy'].get('name')!r} (fingerprint {trained}) "
            f"but the policy in use is {name!r} (fingerprint {wanted}); train a critic on chunks of this policy or serve the critic's own policy."
        )
    if token_form is not None and token_form != config.get("token_form"):
        raise IncompatibleCritic(
            f"Critic {directory} expects visual tokens of form {config.get('token_form')!r} but this policy gives "
            f"{token_form!r}; re-extract tokens and re-train the critic with this qgf."
        )


def load_critic(directory: str | os.PathLike, policy=None, token_form: str | None = None, device: str = "cpu"):
    """Load a deployed critic (see module docstring); `policy` is an identity dict, a fingerprint string or None."""
    import torch
    from safetensors.torch import load_file

    from qgf_core.critic.modeling_critic import CriticEnsemble, build_critic

    directory = Path(directory)
    config = read_critic_config(directory)
    check_compatible(config, directory, policy, token_form)
    arch = CriticConfig.from_dict(config["architecture"])
    members = [
        build_critic(arch, config["state_dim"], tuple(config["token_shape"]), config["action_dim"], config["chunk_size"])
        for _ in range(int(config["members"]))
    ]
    ensemble = CriticEnsemble(members)
    try:
        state = load_file(str(directory / WEIGHTS))
    except Exception as exc:  # noqa: BLE001 - a truncated or corrupt file (safetensors' own error type)
        raise QGFError(f"{directory / WEIGHTS} is not a readable safetensors file ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__}); "
                       "re-run `qgf train`.") from None
    try:
        ensemble.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise QGFError(f"{directory / WEIGHTS} does not match its {CONFIG} ({str(exc).splitlines()[0]}); re-run `qgf train`.") from None
    critic = ensemble.members[0] if ensemble.num_members == 1 else ensemble
    from qgf_core.device import resolve_device

    critic = critic.to(torch.device(resolve_device(device))).eval()
    critic.requires_grad_(False)
    critic.qgf_config = config
    critic.qgf_dir = directory
    return critic


def critic_identity(directory: str | os.PathLike) -> dict:
    """What a recording session stores about the critic that guided it."""
    directory = Path(directory)
    config = read_critic_config(directory)
    return {
        "name": directory.name,
        "path": str(directory),
        "fingerprint": file_sha256(directory / WEIGHTS)[:16],
        "policy_fingerprint": (config.get("policy") or {}).get("fingerprint"),
        "members": config.get("members"),
        "selected_epoch": config.get("selected_epoch"),
        "val_td_loss": config.get("val_td_loss"),
    }
