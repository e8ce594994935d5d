"""Write a "qgf" lerobot policy folder (what `qgf export` does): config.json + lerobot's processor files.

    <folder>/config.json                  QGFConfig: "type": "qgf", the SmolVLA, the critic, the guidance
    <folder>/policy_preprocessor.json     lerobot's rename / batch / device steps
    <folder>/policy_postprocessor.json    lerobot's device(cpu) step
    <folder>/qgf_export.json              provenance: policy identity (fingerprint), critic identity, qgf version
    <folder>/README.md                    the model card (YAML front matter, intended use, data, guidance)
    <folder>/smolvla/, <folder>/critic/   only with copy=True: the parts themselves, named relatively

With copy=True the folder is self-contained and hub-ready: strict JSON, no path of this machine anywhere
(the identities name the parts by their folder names, the copied critic's policy path is dropped: qgf
matches policies by fingerprint), a model card for it and one for the critic, so `hf upload USER/REPO
FOLDER` publishes it and `hf download USER/REPO --local-dir X` gives a folder lerobot loads as it is.

Both parts are loaded once here, so a folder whose critic belongs to other weights is refused now, not
at the robot.
"""

from __future__ import annotations

import shutil
from copy import deepcopy
from pathlib import Path

from qgf_core import __version__
from qgf_core.errors import QGFError
from qgf_core.files import write_text_atomic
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
    from qgf_core.critic.artifact import publishable, strict_json

    policy_ident = dict(frozen.identity)
    critic_ident = critic_identity(critic_dir) if critic_dir is not None else None
    if copy:  # name the parts as the folder does, never by a path of this machine
        policy_ident["path"] = smolvla_name
        if critic_ident is not None:
            critic_ident["path"] = critic_name
            publishable(out / "critic", drop_policy_path=True)
    info = {
        "format": "qgf-lerobot-policy",
        "version": 1,
        "qgf_version": __version__,
        "policy": policy_ident,
        "critic": critic_ident,
        "guidance": config.guidance.to_dict() if critic_dir is not None else None,
    }
    write_text_atomic(out / EXPORT_INFO, strict_json(info))
    write_text_atomic(out / "README.md", _model_card(out, info, config, copy=copy))
    return out


def _model_card(out: Path, info: dict, config, *, copy: bool) -> str:
    """The policy folder's model card: YAML front matter for the hub, what it is, intended use, data, guidance, use."""
    policy, critic, guidance = info["policy"], info["critic"], info["guidance"]
    name = policy.get("name") or "SmolVLA"
    front = ["---", "library_name: lerobot", "pipeline_tag: robotics",
             "tags:", "- robotics", "- lerobot", "- smolvla", "- qgf", "- guided-action-flow"]
    if "/" in name and not name.startswith((".", "/")):
        front.append(f"base_model: {name}")
    front.append("---")
    if critic is not None:
        what = (f"the frozen SmolVLA `{name}` (fingerprint `{policy.get('fingerprint')}`) with its flow sampler steered by the "
                f"chunk critic `{critic.get('name')}` (fingerprint `{critic.get('fingerprint')}`), Guided Action Flow")
    else:
        what = f"the frozen SmolVLA `{name}` (fingerprint `{policy.get('fingerprint')}`) with guidance off: stock SmolVLA, bit for bit"
    lines = [
        *front, "",
        f"# {out.name}: {name}" + (f" guided by critic {critic.get('name')}" if critic else " (frozen)"),
        "",
        f"A lerobot policy folder of type `qgf` written by `qgf export` (qgf {info['qgf_version']}): {what}. "
        "The SmolVLA's weights are never changed.",
        "",
        "## Intended use",
        "",
        "- The task and embodiment the SmolVLA and the critic were trained on, through lerobot's own scripts "
        "(`lerobot-eval`, `lerobot-rollout`) with the `lerobot_policy_qgf` plugin installed (qgf's `install.sh`).",
        "- Not for other robots, tasks or policies; the critic belongs to these SmolVLA weights only.",
        "",
        "## Data",
        "",
        ("- The critic's training data and validation figures: `critic/README.md`." if copy and critic else
         "- The critic's training data and validation figures: the critic folder's README.md." if critic else
         "- No critic."),
        "",
        "## Guidance",
        "",
        f"- Actions executed per 50-action chunk (n_action_steps): {config.n_action_steps}; noise seed: {config.noise_seed}",
    ]
    if guidance:
        lines += [f"- `{k}`: {v}" for k, v in guidance.items()]
    lines += [
        "", "## Use", "", "```bash",
        *((f"hf upload USER/REPO {out.name}   # from the folder above this one: publish it",
           "hf download USER/REPO --local-dir policies/guided",) if copy else
          ("# this folder names its parts by paths on this machine; `qgf export --copy` writes one to publish",)),
        "lerobot-eval --env.type=qgf_bottle_box --policy.path=policies/guided --eval.n_episodes=10 --eval.batch_size=1",
        "```", "",
    ]
    return "\n".join(lines)


def read_policy_folder(folder: str | Path) -> dict | None:
    """What a folder written by `qgf export` runs, for `qgf serve --policy FOLDER`; None when `folder` is not one.

    Returns {"smolvla": spec, "critic": Path or None, "guidance": GuidanceConfig, "noise_seed": int or None}, the
    parts' relative names resolved against the folder (a `--copy` folder, or one downloaded from the hub).
    Plain JSON, no lerobot import: serve decides before it loads anything.
    """
    import json

    folder = Path(folder).expanduser()
    config_path = folder / "config.json"
    if not config_path.is_file():
        return None
    try:
        config = json.loads(config_path.read_text())
    except (OSError, ValueError):
        return None  # not ours to judge: the SmolVLA loader says what is wrong with it
    if not isinstance(config, dict) or config.get("type") != "qgf":
        return None

    def part(name: str | None, what: str) -> str | None:
        if not name:
            return None
        local = folder / name
        if local.exists():
            return str(local)
        if Path(name).is_absolute():
            raise QGFError(f"{config_path} names its {what} {name}, which is not on this machine; export the folder with --copy.")
        return name  # a hub id (SmolVLA only)

    critic = part(config.get("critic"), "critic")
    if critic is not None and not Path(critic).is_dir():
        raise QGFError(f"{config_path} names the critic {config.get('critic')!r}, which is not in the folder; export the folder with --copy.")
    return {
        "smolvla": part(config.get("smolvla"), "SmolVLA"),
        "critic": Path(critic) if critic is not None else None,
        "guidance": _guidance(config.get("guidance") or {}, config_path),
        "noise_seed": config.get("noise_seed"),
    }


def _guidance(fields: dict, config_path: Path) -> GuidanceConfig:
    try:
        return GuidanceConfig.from_dict(fields)
    except (TypeError, ValueError) as exc:
        raise QGFError(f"{config_path} has a guidance block this qgf cannot read ({exc}); export the folder again with this qgf.") from None
