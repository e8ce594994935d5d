"""Load a frozen SmolVLA from a checkpoint directory or a hub id, offline-friendly.

A directory saved by `save_policy` names its VLM/tokenizer relatively ("tiny_vlm"); here that name is
resolved to `<checkpoint>/tiny_vlm`, or to the packaged `qgf_core/assets/tiny_vlm` when the
checkpoint has no copy. A hub id works only with network or a populated cache; offline it fails with
one sentence saying so.
"""

from __future__ import annotations

import contextlib
import io
import json
import re
from pathlib import Path

from qgf_core.errors import QGFError
from qgf_core.files import file_sha256
from qgf_core.policy.tiny import TINY_VLM_DIRNAME, packaged_tiny_vlm_dir

MODEL_FILE = "model.safetensors"
_HUB_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+$")


def shipped_policy_dir() -> Path:
    """Where the project's shipped base policy lives (qgf_core/assets/base_policy)."""
    return Path(__file__).resolve().parent.parent / "assets" / "base_policy"


def fingerprint(model_file: str | Path) -> str:
    """First 16 hex digits of the sha256 of a model.safetensors."""
    return file_sha256(model_file)[:16]


def policy_identity(path: str | Path, name: str | None = None) -> dict:
    """{"name": dir name (or `name`), "path": as given, "fingerprint": sha256[:16] of model.safetensors}.

    Critics and chunk stores compare `fingerprint`, never paths.
    """
    p = Path(path)
    model_file = p / MODEL_FILE
    if not model_file.is_file():
        raise QGFError(f"{model_file} does not exist; point at a SmolVLA checkpoint directory that holds {MODEL_FILE}.")
    return {"name": name or p.resolve().name, "path": str(path), "fingerprint": fingerprint(model_file)}


def _resolve_vlm(name: str, checkpoint: Path) -> str:
    """A relative VLM name inside the checkpoint, then the packaged tiny VLM; else unchanged (hub id/abs path)."""
    if not Path(name).is_absolute() and (checkpoint / name).is_dir():
        return str((checkpoint / name).resolve())
    if name == TINY_VLM_DIRNAME:
        return str(packaged_tiny_vlm_dir())
    return name


def _tokenizer_name(checkpoint: Path) -> str | None:
    cfg_file = checkpoint / "policy_preprocessor.json"
    if not cfg_file.is_file():
        raise QGFError(f"{cfg_file} does not exist; the checkpoint lacks lerobot's preprocessor, re-save it with its processors.")
    for step in json.loads(cfg_file.read_text()).get("steps", []):
        if step.get("registry_name") == "tokenizer_processor":
            return step.get("config", {}).get("tokenizer_name")
    return None


def _hub_snapshot(repo_id: str) -> Path:
    """Download (or find in the cache) a hub policy's files; one clear sentence when that fails."""
    try:
        from huggingface_hub import snapshot_download

        return Path(snapshot_download(repo_id, allow_patterns=["*.json", "*.safetensors"]))
    except Exception as exc:  # offline mode, no network, unknown repo: all need the same advice
        from huggingface_hub import constants

        offline = " (HF_HUB_OFFLINE is set)" if constants.HF_HUB_OFFLINE else ""
        raise QGFError(
            f"Policy {repo_id!r} is not a local directory and could not be fetched from the Hugging Face hub{offline}: "
            f"it is not in the local cache and the hub is unreachable or has no such repo ({type(exc).__name__}); "
            f"connect to the network, or pass an existing checkpoint directory."
        ) from None


def load_policy(spec: str | Path | None, device: str = "auto"):
    """Load a frozen SmolVLA: a local checkpoint directory, a hub id, or None for the shipped base policy.

    Returns a `FrozenPolicy` (parameters frozen, guidance hook installed). Missing paths, offline
    unknown hub ids and non-SmolVLA directories raise one QGFError sentence.
    """
    from qgf_core.device import resolve_device

    name = None
    if spec is None:
        checkpoint = shipped_policy_dir()
        if not (checkpoint / "config.json").is_file():
            raise QGFError(
                f"No shipped base policy is installed (expected {checkpoint}); pass --policy with a SmolVLA checkpoint "
                f"directory or hub id."
            )
        name = "qgf-base-policy"
    else:
        p = Path(spec).expanduser()
        if p.exists():
            if not p.is_dir():
                raise QGFError(f"Policy {spec} is a file; pass the checkpoint directory that holds config.json and {MODEL_FILE}.")
            checkpoint = p
        elif _HUB_ID.match(str(spec)) and not str(spec).startswith((".", "~")):
            checkpoint = _hub_snapshot(str(spec))
            name = str(spec)
        else:
            raise QGFError(f"Policy directory {spec} does not exist; pass a SmolVLA checkpoint directory or a hub id like lerobot/smolvla_base.")
    device = resolve_device(device)
    return _load_dir(checkpoint, device, name=name, path_as_given=str(spec) if spec is not None else str(checkpoint))


def _load_dir(checkpoint: Path, device: str, *, name: str | None, path_as_given: str):
    import torch  # noqa: F401  (import order: torch before lerobot)

    from qgf_core.lerobot_imports import lean_policies

    lean_policies()  # only SmolVLA's modules, not every lerobot policy's (qgf_core/lerobot_imports.py)
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    from qgf_core.policy.frozen import FrozenPolicy

    for required in ("config.json", MODEL_FILE):
        if not (checkpoint / required).is_file():
            raise QGFError(f"{checkpoint} has no {required}; it is not a complete SmolVLA checkpoint directory.")
    kind = _policy_type(checkpoint)
    if kind != "smolvla":  # before parsing: only SmolVLA's configuration class is imported
        raise QGFError(f"{checkpoint} holds a {kind!r} policy; qgf guides SmolVLA policies only.")
    try:
        cfg = PreTrainedConfig.from_pretrained(str(checkpoint))
    except Exception as exc:
        raise QGFError(f"{checkpoint / 'config.json'} is not a lerobot policy config ({type(exc).__name__}: {exc}).") from None
    if not isinstance(cfg, SmolVLAConfig):
        raise QGFError(f"{checkpoint} holds a {cfg.type!r} policy; qgf guides SmolVLA policies only.")
    cfg.vlm_model_name = _resolve_vlm(cfg.vlm_model_name, checkpoint)
    cfg.device = device
    tok = _tokenizer_name(checkpoint)
    overrides = {"device_processor": {"device": device}}
    if tok is not None:
        overrides["tokenizer_processor"] = {"tokenizer_name": _resolve_vlm(tok, checkpoint)}
    try:
        with contextlib.redirect_stdout(io.StringIO()):  # lerobot prints progress lines while loading
            policy = SmolVLAPolicy.from_pretrained(str(checkpoint), config=cfg)
            pre, post = _load_processors(checkpoint, overrides)
    except OSError as exc:
        raise QGFError(
            f"Could not load the VLM {cfg.vlm_model_name!r} that policy {checkpoint} is built on: it is not in the local "
            f"cache and the hub is unreachable ({type(exc).__name__}); connect to the network or use a checkpoint with a local VLM."
        ) from None
    identity = policy_identity(checkpoint, name=name)
    identity["path"] = path_as_given
    return FrozenPolicy(policy, pre, post, identity=identity, device=device)


def _policy_type(checkpoint: Path) -> str | None:
    try:
        config = json.loads((checkpoint / "config.json").read_text())
    except (OSError, ValueError) as exc:
        raise QGFError(f"{checkpoint / 'config.json'} is not a lerobot policy config ({type(exc).__name__}: {exc}).") from None
    return config.get("type") if isinstance(config, dict) else None


def _load_processors(checkpoint: Path, preprocessor_overrides: dict):
    """The checkpoint's saved pre/post processors, as `lerobot.policies.factory.make_pre_post_processors(cfg,
    pretrained_path=...)` loads them for a SmolVLA, without importing the factory (and every policy it imports)."""
    from lerobot.processor import (
        AbsoluteActionsProcessorStep,
        PolicyProcessorPipeline,
        RelativeActionsProcessorStep,
        batch_to_transition,
        policy_action_to_transition,
        transition_to_batch,
        transition_to_policy_action,
    )
    from lerobot.utils.constants import POLICY_POSTPROCESSOR_DEFAULT_NAME, POLICY_PREPROCESSOR_DEFAULT_NAME

    pre = PolicyProcessorPipeline.from_pretrained(
        pretrained_model_name_or_path=str(checkpoint), config_filename=f"{POLICY_PREPROCESSOR_DEFAULT_NAME}.json",
        overrides=preprocessor_overrides, to_transition=batch_to_transition, to_output=transition_to_batch,
    )
    post = PolicyProcessorPipeline.from_pretrained(
        pretrained_model_name_or_path=str(checkpoint), config_filename=f"{POLICY_POSTPROCESSOR_DEFAULT_NAME}.json",
        overrides={}, to_transition=policy_action_to_transition, to_output=transition_to_policy_action,
    )
    relative = next((s for s in pre.steps if isinstance(s, RelativeActionsProcessorStep)), None)
    for step in post.steps if relative is not None else ():
        if isinstance(step, AbsoluteActionsProcessorStep) and step.relative_step is None:
            step.relative_step = relative  # what the factory re-links after loading
    return pre, post


def resolve_policy(given, named: dict, *, made: str, remedy: str, device: str = "auto"):
    """The policy that made some data, checked by fingerprint: what `qgf align` and `qgf extract` both need.

    `given`: a FrozenPolicy, a checkpoint spec, or None for the one policy the sources name.
    `named`: each source (a dataset directory, a chunk store) -> the policy identity it records, or
    None when it records none. `made` is the verb for messages ("recorded", "aligned"); `remedy` ends
    the sentence refusing a mismatch. Every failure is one QGFError sentence naming the source.
    """
    recorded = {source: ident for source, ident in named.items() if ident}
    if given is None:
        unnamed = [source for source, ident in named.items() if not ident]
        if unnamed or not recorded:
            raise QGFError(f"{unnamed[0] if unnamed else 'The data'} does not record which policy {made} it; pass --policy.")
        if len({ident.get("fingerprint") for ident in recorded.values()}) > 1:
            raise QGFError(f"The sources were {made} with different policies; align each policy's datasets into its own file.")
        first = next(iter(recorded.values()))
        spec = first.get("path") or first.get("name")
        try:
            policy = load_policy(spec, device=device)
        except QGFError as exc:  # e.g. made on another machine: say which policy is needed
            raise QGFError(f"{exc} (The data was {made} with policy {first.get('name')!r}; pass --policy with its checkpoint.)") from None
        label = f"the policy loaded from {spec}"
    else:
        policy = load_policy(str(given), device=device) if isinstance(given, (str, Path)) else given
        label = "--policy"
    mine = policy.identity
    for source, ident in recorded.items():
        if ident.get("fingerprint") != mine.get("fingerprint"):
            raise QGFError(
                f"{source} was {made} with policy {ident.get('name')!r} (fingerprint {ident.get('fingerprint')}) but {label} "
                f"is {mine.get('name')!r} ({mine.get('fingerprint')}); {remedy}."
            )
    return policy
