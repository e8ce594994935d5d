"""The deployed critic directory (docs/architecture.md, "A critic"): save, load, identify, and the policy it runs with.

    model.safetensors   the K critic members as `members.<k>.*` (no value model, no target critic)
    config.json         architecture, dimensions, token form, policy, chunk file, selected epoch, ...
                        (strict JSON: an undefined number, such as the TD loss of a Monte-Carlo critic, is null)
    README.md           the model card (YAML front matter, intended use, data, figures): the folder is what
                        `hf upload USER/REPO DIR` publishes and `hf download` brings back

`load_critic` returns a `ChunkCritic` (output (B,)) when K = 1 and a `CriticEnsemble` (output (B, K))
when K > 1, in eval mode with requires_grad False on every parameter, and with the loaded config.json
as the attribute `qgf_config` (a dict) and the directory as `qgf_dir`. `policy_for_critic` is the one
critic -> policy resolver (`qgf serve`, `export`, `record`, `probe`).
"""

from __future__ import annotations

import json
import os
from datetime import datetime, timezone
from pathlib import Path

from qgf_core import __version__
from qgf_core.critic.configuration_critic import CriticConfig
from qgf_core.errors import IncompatibleCritic, QGFError
from qgf_core.files import file_sha256, read_versioned_json, write_bytes_atomic, write_text_atomic

FORMAT, VERSION = "qgf-critic", 1
WEIGHTS, CONFIG = "model.safetensors", "config.json"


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
    write_bytes_atomic(directory / WEIGHTS, save(tensors))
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
    write_text_atomic(directory / CONFIG, strict_json(config))
    write_model_card(directory)
    return directory


def finite_or_none(value):
    """`value` with every NaN / infinity inside it replaced by None (JSON has no such numbers)."""
    if isinstance(value, float):
        return value if value == value and value not in (float("inf"), float("-inf")) else None
    if isinstance(value, dict):
        return {k: finite_or_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_or_none(v) for v in value]
    return value


def strict_json(payload) -> str:
    """Strict JSON text (`allow_nan=False`): what any JSON reader, the hub's included, accepts."""
    return json.dumps(finite_or_none(payload), indent=2, allow_nan=False) + "\n"


# The figures a model card lists, (quality key, what it is); every one is in config.json's "quality".
CARD_FIGURES = [
    ("auroc", "AUROC of Q for eventual success, at matched phase"),
    ("q_terminal_failure", "mean Q on terminal-failure chunks (calibrated: near 0)"),
    ("q_reward", "mean Q on reward chunks (calibrated: near 1)"),
    ("same_obs_rank_accuracy", "chunk pairs from one observation ranked right"),
    ("action_spread", "std of Q over the sampler's draws for one observation"),
]


def model_card(directory: str | os.PathLike, config: dict | None = None) -> str:
    """The critic's model card: YAML front matter for the hub, then intended use, data, figures and use."""
    directory = Path(directory)
    config = config if config is not None else json.loads((directory / CONFIG).read_text())
    policy = config.get("policy") or {}
    train = config.get("train") or {}
    quality = finite_or_none(config.get("quality") or {})
    name, policy_name = directory.name, policy.get("name") or "unknown"
    front = ["---", "library_name: qgf", "pipeline_tag: robotics",
             "tags:", "- robotics", "- lerobot", "- smolvla", "- guided-action-flow", "- critic"]
    if "/" in policy_name and not policy_name.startswith((".", "/")):
        front.append(f"base_model: {policy_name}")  # a hub id: the hub links the critic to its policy
    front.append("---")
    target = {"mc": "Monte-Carlo returns", "iql": "bootstrapped IQL targets"}.get(train.get("target"), train.get("target") or "?")
    budget = f"{train['steps']} steps" if train.get("steps") else f"{train.get('epochs', '?')} epochs"
    lines = [
        *front, "",
        f"# QGF chunk critic `{name}`",
        "",
        f"A critic Q(s, z, a) of 50-step action chunks for the frozen SmolVLA policy `{policy_name}` (weights fingerprint "
        f"`{policy.get('fingerprint')}`), trained offline by qgf (Guided Action Flow). At inference it steers "
        "that policy's flow sampler with its gradient, or re-ranks the sampler's draws; the policy itself is never changed.",
        "",
        "## Intended use",
        "",
        f"- Guiding `{policy_name}` on the task and embodiment its rollouts were recorded on: `qgf serve --critic DIR`, "
        "`qgf record --critic DIR`, `qgf export OUT --critic DIR` (a lerobot policy folder).",
        "- Not for another policy: qgf refuses a critic whose policy fingerprint differs. Not a policy by itself, and not a "
        "safety check: a high Q is the critic's estimate of success, measured below on held-out episodes only.",
        "",
        "## Data",
        "",
        f"- Chunk store `{config.get('chunk_file')}` (sha256 `{str(config.get('chunk_file_sha'))[:16]}...`): the policy's own "
        "rollouts, aligned into normalized chunks with reward and terminal flags (qgf align), with the policy's visual tokens "
        f"(`{config.get('token_form')}`, {config.get('token_shape')}).",
        f"- Training: {target}, {budget}, selection by {config.get('selected_by') or train.get('select_by') or 'validation'}, "
        f"{config.get('members', 1)} member(s), seed {train.get('seed')}; `config.json` holds every setting.",
    ]
    provenance = directory / "provenance.json"
    if provenance.is_file():
        data = json.loads(provenance.read_text()).get("data")
        if data:
            lines.append(f"- {data}")
    for step in config.get("lineage") or []:  # the deployment loop's rounds, oldest first
        if step.get("round") == 0:
            lines.append(f"- Round 0: critic `{step.get('critic')}`, {step.get('data_episodes')} episodes (`{step.get('data')}`).")
        else:
            sessions = ", ".join(f"{n} ({s.get('episodes')} episodes, {'guided by ' + s['critic']['name'] + ' at beta ' + format(s.get('beta'), 'g') if s.get('critic') else 'frozen'})"
                                 for n, s in (step.get("sessions") or {}).items())
            lines.append(f"- Round {step.get('round')}: continued from `{step.get('init_from')}` on {sessions}.")
    guidance = config.get("guidance") or {}
    if guidance.get("beta") is not None:
        lines += ["", "## Guidance", "", f"- Default beta {guidance['beta']:g} (used when no --beta is given): {guidance.get('measured') or 'not measured'}."]
    lines += ["", "## Figures", ""]
    shown = [(k, text) for k, text in CARD_FIGURES if isinstance(quality.get(k), (int, float))]
    if shown:
        lines += [f"On {quality.get('val_chunks')} chunks of {quality.get('val_episodes')} validation episodes "
                  "(episodes the critic was not trained on):", "", "| figure | value |", "|---|---|"]
        lines += [f"| {text} | {quality[k]:.3f} |" for k, text in shown]
    else:
        lines.append("Not measured yet (`qgf train` measures them after training: quality.json).")
    lines += [f"\n![{png[:-4]}]({png})" for png in ("quality.png", "curves.png") if (directory / png).is_file()]
    lines += ["", "## Use", "", "```bash",
              f"hf download USER/REPO --local-dir data/critics/{name}   # or this folder as it is",
              f"qgf record --critic data/critics/{name} --episodes 40      # guided evaluation episodes",
              f"qgf serve --critic data/critics/{name}                     # lerobot's async-inference protocol",
              "```", ""]
    return "\n".join(lines)


def publishable(directory: str | os.PathLike, *, drop_policy_path: bool = False) -> Path:
    """Make a critic folder what the hub takes: config.json and quality.json as strict JSON (writers that add
    figures after `save_critic`, such as quality's, may leave NaN), the model card up to date, and with
    `drop_policy_path` no path of this machine (the policy is matched by fingerprint, never by path)."""
    directory = Path(directory)
    for name in (CONFIG, "quality.json"):
        path = directory / name
        if path.is_file():
            payload = json.loads(path.read_text())  # Python's reader takes the NaN it wrote
            if name == CONFIG and drop_policy_path and isinstance(payload.get("policy"), dict):
                payload["policy"] = {**payload["policy"], "path": None}
            write_text_atomic(path, strict_json(payload))
    return write_model_card(directory)


def write_model_card(directory: str | os.PathLike) -> Path:
    """(Re)write README.md, the model card, from the folder's config.json (call again once quality is measured)."""
    path = Path(directory) / "README.md"
    write_text_atomic(path, model_card(directory))
    return path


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


def guidance_for(directory: str | os.PathLike, guidance, beta_given: bool = True):
    """(GuidanceConfig, why) for guiding with the critic in `directory`: `guidance` as given, except that a
    beta nobody typed becomes the critic's own (config.json "guidance": {"beta": ..., "measured": ...}),
    the strength measured best for it; the paper's beta 2 rarely carries over to another critic's scale."""
    from dataclasses import replace

    own = (read_critic_config(directory).get("guidance") or {})
    if beta_given or own.get("beta") is None:
        why = "--beta as given" if beta_given else "the paper's default (this critic stores no beta of its own)"
        return guidance, why
    beta = float(own["beta"])
    chosen = replace(guidance, beta=beta)
    chosen.beta_given = False
    return chosen, "the critic's own, measured for it (config.json guidance; --beta overrides)"


def policy_for_critic(policy: str | None, critic_dir: str | os.PathLike | None) -> str | None:
    """The SmolVLA to run a critic with, as a `load_policy` spec: what serve, export, record and probe load.

    `policy` (--policy) when given (`load_critic` then checks its fingerprint); with no critic, `policy` as
    it is (None: the shipped base policy). Otherwise the checkpoint the critic records, when it is on this
    machine; else None when the critic belongs to the shipped base policy (the shipped critic, or any critic
    trained on it elsewhere: critics record no machine's path for it). Any other critic is refused in one
    sentence asking for --policy.
    """
    if policy is not None or critic_dir is None:
        return policy
    ident = read_critic_config(critic_dir).get("policy") or {}
    path = ident.get("path")
    if path and Path(path).expanduser().exists():
        return path
    from qgf_core.policy.loading import fingerprint, shipped_policy_dir

    shipped = shipped_policy_dir() / "model.safetensors"
    if shipped.exists() and ident.get("fingerprint") == fingerprint(shipped):
        return None
    raise QGFError(
        f"Critic {critic_dir} belongs to policy {ident.get('name')!r} at {path!r}, which is not on this machine; "
        "pass --policy with that checkpoint directory (its fingerprint is checked)."
    )


def critic_label(directory: str | os.PathLike) -> str:
    """How commands name a critic to the user: "the shipped critic" (also a copy of it, by fingerprint), else "critic NAME"."""
    from qgf_core.paths import shipped_critic_dir

    directory = Path(directory)
    shipped = shipped_critic_dir() / WEIGHTS
    if shipped.is_file() and (directory / WEIGHTS).is_file() and file_sha256(directory / WEIGHTS) == file_sha256(shipped):
        return "the shipped critic"
    return f"critic {directory.name}"
