"""Write a "qgf" lerobot policy folder (what `qgf export` does): config.json + lerobot's processor files.

    <folder>/config.json                  QGFConfig: "type": "qgf", the SmolVLA, the critic, the guidance
    <folder>/policy_preprocessor.json     lerobot's rename / batch / device steps
    <folder>/policy_postprocessor.json    lerobot's device(cpu) step
    <folder>/qgf_export.json              provenance: policy identity (fingerprint), critic identity, qgf version
    <folder>/smolvla/, <folder>/critic/   only with copy=True: the parts themselves, named relatively

Both parts are loaded once here, so a folder whose critic belongs to other weights is refused now, not
at the robot.
"""

from __future__ import annotations

import shutil
from copy import deepcopy
from pathlib import Path

from qgf_core import __version__
from qgf_core.errors import QGFError
from qgf_core.files import write_json_atomic
from qgf_core.guidance.configuration_guidance import GuidanceConfig

EXPORT_INFO = "qgf_export.json"


def write_policy_folder(
    out_dir: str | Path,
    *,
    policy: str | None = None,
    critic: str | Path | None = None,
    guidance: GuidanceConfig | None = None,
    noise_seed: int | None = None,
    n_action_steps: int | None = None,
    copy: bool = False,
    device: str = "auto",
    overwrite: bool = False,
) -> Path:
    """Write the folder (see module docstring) and return it.

    policy: SmolVLA checkpoint directory or hub id; None: the critic's own policy, or the shipped one.
    critic: critic directory, or None for the frozen policy (the folder is then stock SmolVLA, bit for bit).
    copy: copy the SmolVLA and critic into the folder and name them relatively (a self-contained folder);
        otherwise the folder names them by absolute path (hub ids as given).
    """
    from qgf_core.critic.artifact import critic_identity, load_critic, policy_for_critic
    from qgf_core.device import resolve_device
    from qgf_core.lerobot_policy.configuration_qgf import QGFConfig
    from qgf_core.lerobot_policy.processor_qgf import make_qgf_pre_post_processors
    from qgf_core.policy.loading import load_policy, shipped_policy_dir

    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise QGFError(f"{out} is a file; pass a directory for the policy folder.")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise QGFError(f"{out} already exists and is not empty; pass --overwrite or another directory.")
    critic_dir = Path(critic) if critic is not None else None
    if critic_dir is not None and not critic_dir.is_dir():
        raise QGFError(f"Critic directory {critic_dir} does not exist; pass a directory written by `qgf train`.")
    spec = policy_for_critic(policy, critic_dir)
    frozen = load_policy(spec, device="cpu")
    if critic_dir is not None:
        load_critic(critic_dir, policy=frozen.identity, token_form=frozen.token_form)  # refuses a mismatched critic now
    local = Path(spec).expanduser() if spec is not None else shipped_policy_dir()
    if copy and not local.is_dir():
        raise QGFError(f"--copy needs a local SmolVLA checkpoint directory; {spec!r} is a hub id.")

    out.mkdir(parents=True, exist_ok=True)
    if copy:
        for src, name in ((local, "smolvla"), (critic_dir, "critic")):
            if src is not None:
                shutil.rmtree(out / name, ignore_errors=True)
                shutil.copytree(src, out / name)
        smolvla_name, critic_name = "smolvla", ("critic" if critic_dir is not None else None)
    else:
        smolvla_name = str(local.resolve()) if local.is_dir() else str(spec)
        critic_name = str(critic_dir.resolve()) if critic_dir is not None else None

    cfg = frozen.policy.config
    config = QGFConfig(
        smolvla=smolvla_name,
        critic=critic_name,
        guidance=deepcopy(guidance) if guidance is not None else GuidanceConfig(),
        noise_seed=noise_seed,
        n_action_steps=int(n_action_steps if n_action_steps is not None else cfg.n_action_steps),
        chunk_size=int(cfg.chunk_size),
        input_features=deepcopy(cfg.input_features),
        output_features=deepcopy(cfg.output_features),
        device=resolve_device(device),
        push_to_hub=False,  # lerobot's default would push on save
    )
    config._save_pretrained(out)
    pre, post = make_qgf_pre_post_processors(config)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    info = {
        "format": "qgf-lerobot-policy",
        "version": 1,
        "qgf_version": __version__,
        "policy": frozen.identity,
        "critic": critic_identity(critic_dir) if critic_dir is not None else None,
        "guidance": config.guidance.to_dict() if critic_dir is not None else None,
    }
    write_json_atomic(out / EXPORT_INFO, info)
    return out
