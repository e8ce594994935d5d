"""The critics under data/critics side by side (`qgf critics`): what each was trained on and how good it is.

Reads only each directory's config.json (no torch). A directory is listed as unfinished when it has no
model.safetensors or no config.json, or when its config says `"finished": false` (a training run that
has not ended; `--critic latest` skips those). Every number under config.json's "quality" dict (what
`qgf train` measures on the validation episodes: AUROC, calibration, action spread, ...) gets a
column, whatever its keys; a critic without one shows "–". `score_on` replaces those figures by the same
ones measured on one chunk store for every critic (torch), so critics trained on different data compare.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

from qgf_core.paths import critics_dir

WEIGHTS, CONFIG = "model.safetensors", "config.json"
MISSING = "–"


@dataclass
class CriticEntry:
    name: str  # directory name (what --critic data/critics/<name> points at)
    path: Path  # the directory
    finished: bool  # weights and config present, and not flagged unfinished by a running `qgf train`
    status: str  # "ready", or why it is not (missing files, unfinished run, unreadable config)
    created_at: str | None = None  # config.json's created_at (ISO, UTC)
    policy: str | None = None  # name of the policy it was trained for
    policy_fingerprint: str | None = None  # that policy's fingerprint
    members: int | None = None  # ensemble size K
    selected_epoch: int | None = None  # checkpoint selected by validation
    selected_step: int | None = None  # optimizer step of that checkpoint (when the trainer records it)
    val_td_loss: float | None = None  # validation TD loss of the selected checkpoint
    quality: dict[str, float | int | None] = field(default_factory=dict)  # every number under config.json's "quality"
    sort_time: float = 0.0  # created_at (or the directory's mtime) as a timestamp, for newest-first


def _numbers(d: dict, prefix: str = "") -> dict[str, float | int | None]:
    """The numbers of a (possibly nested) dict, nested keys joined with '.'; None stays (shown as –)."""
    out: dict[str, float | int | None] = {}
    for key, value in d.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_numbers(value, f"{name}."))
        elif value is None or (isinstance(value, (int, float)) and not isinstance(value, bool)):
            out[name] = value
    return out


def _timestamp(created: str | None, path: Path) -> float:
    if created:
        try:
            return datetime.fromisoformat(created).timestamp()
        except ValueError:
            pass
    return path.stat().st_mtime


def read_entry(path: Path) -> CriticEntry:
    path = Path(path)
    has_weights, has_config = (path / WEIGHTS).is_file(), (path / CONFIG).is_file()
    entry = CriticEntry(name=path.name, path=path, finished=False, status="ready")
    missing = [f for f, ok in ((WEIGHTS, has_weights), (CONFIG, has_config)) if not ok]
    config: dict = {}
    if has_config:
        try:
            config = json.loads((path / CONFIG).read_text())
        except (json.JSONDecodeError, OSError) as exc:
            entry.status = f"unreadable {CONFIG} ({getattr(exc, 'msg', exc)})"
        if not isinstance(config, dict):
            config, entry.status = {}, f"unreadable {CONFIG} (not an object)"
    if config:
        policy = config.get("policy") or {}
        entry.created_at = config.get("created_at")
        entry.policy = policy.get("name") if isinstance(policy, dict) else str(policy)
        entry.policy_fingerprint = policy.get("fingerprint") if isinstance(policy, dict) else None
        entry.members = config.get("members")
        entry.selected_epoch = config.get("selected_epoch")
        entry.selected_step = config.get("selected_step")
        loss = config.get("val_td_loss")
        entry.val_td_loss = float(loss) if isinstance(loss, (int, float)) and math.isfinite(loss) else None
        quality = config.get("quality")
        entry.quality = _numbers(quality) if isinstance(quality, dict) else {}
    if missing:
        entry.status = f"unfinished: no {' and no '.join(missing)}"
    elif config.get("finished") is False:
        entry.status = "unfinished: training has not ended"
    elif entry.status == "ready":
        entry.finished = True
    entry.sort_time = _timestamp(entry.created_at, path)
    return entry


def list_critics(data_dir: str | os.PathLike | None = None, directory: str | os.PathLike | None = None) -> list[CriticEntry]:
    """Every critic directory under data/critics (or `directory`), newest first; [] when there is none."""
    base = Path(directory) if directory is not None else critics_dir(data_dir)
    if not base.is_dir():
        return []
    entries = [read_entry(p) for p in base.iterdir() if p.is_dir() and not p.name.startswith(".")]
    return sorted(entries, key=lambda e: (e.sort_time, e.name), reverse=True)


def score_on(entries: list[CriticEntry], chunk_file: str | os.PathLike, *, device: str = "cpu", say=None) -> list[CriticEntry]:
    """The entries with `quality` measured afresh on the validation episodes of `chunk_file` (nothing is written).

    Each critic's own figures come from its own store's validation split, so critics trained on different
    data are scored on different episodes; a store aligned from sessions none of them saw (for example with
    `qgf align ... --val-episodes N-1`) puts them on the same ones. Unfinished critics and critics of
    another policy than the store's are listed without figures, with the reason.
    """
    from dataclasses import replace

    from qgf_core.chunks.store import open_store
    from qgf_core.critic.artifact import check_compatible
    from qgf_core.critic_training.quality import critic_quality
    from qgf_core.errors import IncompatibleCritic, QGFError

    with open_store(chunk_file) as store:
        policy, token_form, token_shape = store.policy, store.token_form, store.token_shape
        val_episodes = store.summary().val_episodes
    if token_shape is None:
        raise QGFError(f"{chunk_file} has no visual tokens (/tokens); run `qgf extract {chunk_file}` before scoring critics on it.")
    if val_episodes == 0:
        raise QGFError(f"{chunk_file} has no validation episodes to score critics on; align it with `qgf align ... --val-episodes N`.")
    out = []
    for e in entries:
        if not e.finished:
            out.append(replace(e, quality={}))
            continue
        try:  # the same checks as loading the critic for guidance, plus the token grid it was built for
            config = json.loads((e.path / CONFIG).read_text())
            check_compatible(config, e.name, policy, token_form)
            if tuple(config.get("token_shape") or ()) != tuple(token_shape):
                raise IncompatibleCritic(f"critic {e.name} expects tokens {tuple(config.get('token_shape') or ())}, the store holds {tuple(token_shape)}")
        except IncompatibleCritic as exc:
            out.append(replace(e, quality={}, finished=False, status=f"not scored on {Path(chunk_file).name}: {exc}"))
            continue
        if say is not None:
            say(f"scoring {e.name} on {chunk_file}")
        figures = critic_quality(e.path, chunk_file, device=device)
        figures.pop("_plot", None)
        out.append(replace(e, quality=_numbers(figures)))
    return out


def quality_keys(entries: list[CriticEntry]) -> list[str]:
    """The union of quality keys, in the order they first appear (newest critic first)."""
    keys: list[str] = []
    for e in entries:
        keys += [k for k in e.quality if k not in keys]
    return keys


def format_number(value) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return MISSING
    if isinstance(value, int):
        return str(value)
    return f"{value:.4g}" if value == 0 or 1e-3 <= abs(value) < 1e4 else f"{value:.3g}"


BASE_COLUMNS = ("critic", "created", "policy", "K", "epoch", "step", "val TD loss")


def rows(entries: list[CriticEntry]) -> tuple[list[str], list[list[str]]]:
    """(headers, one row of printed cells per critic): the fixed columns, then one per quality key."""
    keys = quality_keys(entries)
    table = []
    for e in entries:
        created = MISSING
        if e.created_at:
            created = e.created_at.replace("T", " ").split("+")[0]
        name = e.name if e.finished else f"{e.name} ({e.status})"
        cells = [name, created, e.policy or MISSING, format_number(e.members), format_number(e.selected_epoch),
                 format_number(e.selected_step), format_number(e.val_td_loss)]
        table.append(cells + [format_number(e.quality.get(k)) for k in keys])
    return [*BASE_COLUMNS, *keys], table


def to_json(entries: list[CriticEntry]) -> str:
    payload = [{
        "name": e.name, "path": str(e.path), "finished": e.finished, "status": e.status, "created_at": e.created_at,
        "policy": e.policy, "policy_fingerprint": e.policy_fingerprint, "members": e.members,
        "selected_epoch": e.selected_epoch, "selected_step": e.selected_step, "val_td_loss": e.val_td_loss,
        "quality": {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in e.quality.items()},
    } for e in entries]
    return json.dumps({"format": "qgf-critics", "version": 1, "critics": payload}, indent=2, allow_nan=False) + "\n"


def to_markdown(entries: list[CriticEntry]) -> str:
    headers, table = rows(entries)
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in table]
    return "\n".join(lines) + "\n"


def table_renderable(entries: list[CriticEntry], title: str):
    from rich.table import Table

    headers, table = rows(entries)
    t = Table(title=title, title_justify="left")
    for i, h in enumerate(headers):
        t.add_column(h, justify="left" if i < 3 else "right", no_wrap=i != 0)
    for e, r in zip(entries, table):
        t.add_row(*r, style=None if e.finished else "dim")
    return t


__all__ = ["CriticEntry", "list_critics", "quality_keys", "read_entry", "rows", "score_on", "to_json", "to_markdown", "table_renderable"]
