"""Publishing a critic or an exported policy folder (`qgf push`): what the hub gets, checked before it leaves.

A folder is staged in a temporary copy, never changed in place: a critic is made publishable there (strict
JSON, its policy named by fingerprint only, the model card refreshed), an exported folder must already be
self-contained (`qgf export --copy`). The stage is then checked (strict JSON everywhere, a model card whose
front matter huggingface_hub parses, no path of this machine in any text file) and either uploaded with
`huggingface_hub.HfApi.upload_folder` or, with a local destination, written there with the same file
selection (`huggingface_hub.utils.filter_repo_objects`, the filter `upload_folder` applies): what a later
`hf download REPO --local-dir X` gives back, so a local push can be loaded and tested offline.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Callable

from qgf_core.errors import QGFError

IGNORE_PATTERNS = [".git/*", "**/.git/*", "**/__pycache__/*", "__pycache__/*", "*.tmp", "**/*.tmp", ".cache/*", "**/.cache/*"]
"""Never uploaded: VCS and cache folders, the atomic writers' leftovers."""

TEXT_SUFFIXES = (".json", ".md", ".txt", ".yaml", ".yml", ".csv")


def folder_kind(folder: Path) -> str:
    """"critic" (written by `qgf train`) or "policy" (written by `qgf export`), else one sentence."""
    if not folder.is_dir():
        raise QGFError(f"{folder} is not a directory; pass a critic directory or a folder written by `qgf export --copy`.")
    try:
        config = json.loads((folder / "config.json").read_text())
    except (OSError, ValueError):
        config = None
    if isinstance(config, dict) and config.get("format") == "qgf-critic":
        return "critic"
    if isinstance(config, dict) and config.get("type") == "qgf":
        return "policy"
    raise QGFError(f"{folder} is neither a critic directory nor a `qgf export` folder (no qgf config.json); nothing was pushed.")


def _machine_paths(folder: Path) -> list[str]:
    """Strings that would tie a published file to this machine."""
    import qgf_core

    out = {str(folder.resolve()), str(Path(qgf_core.__file__).resolve().parents[1]), str(Path.home())}
    return sorted(p for p in out if len(p) > 1)


def check_publishable(stage: Path, kind: str, forbidden: list[str]) -> None:
    """Every JSON strict, a parseable model card, no machine path; for a policy folder, its parts inside it."""
    from huggingface_hub import ModelCard

    def refuse(token):
        raise ValueError(f"holds {token}")

    for path in sorted(stage.rglob("*")):
        if not path.is_file() or path.suffix not in TEXT_SUFFIXES:
            continue
        rel = path.relative_to(stage)
        text = path.read_text(errors="replace")
        if path.suffix == ".json":
            try:
                json.loads(text, parse_constant=refuse)
            except ValueError as exc:
                raise QGFError(f"{rel} is not strict JSON ({exc}); the hub's viewers and other languages' readers refuse it.") from None
        for bad in forbidden:
            if bad in text:
                raise QGFError(f"{rel} names {bad}, a path of this machine; export with --copy (or retrain) so the folder names its parts relatively.")
    card = stage / "README.md"
    if not card.is_file():
        raise QGFError(f"{stage.name} has no model card README.md; write one (critics: `qgf train` does; policies: `qgf export`).")
    try:
        ModelCard(card.read_text())
    except Exception as exc:  # huggingface_hub's own parser decides what the hub will show
        raise QGFError(f"README.md's front matter does not parse ({type(exc).__name__}: {exc}).") from None
    if kind == "policy":
        config = json.loads((stage / "config.json").read_text())
        for part in ("smolvla", "critic"):
            name = config.get(part)
            if name and not (stage / name).is_dir():
                raise QGFError(f"The policy folder's {part} {name!r} is not inside it; write it with `qgf export ... --copy` to publish it.")


def stage_for_push(folder: str | os.PathLike, into: Path) -> tuple[Path, str, list[str]]:
    """Copy `folder` into `into` with the upload's file selection, make a critic publishable there, check it."""
    from huggingface_hub.utils import filter_repo_objects

    from qgf_core.critic.artifact import publishable

    folder = Path(folder).expanduser()
    kind = folder_kind(folder)
    files = [p.relative_to(folder).as_posix() for p in sorted(folder.rglob("*")) if p.is_file() and not p.is_symlink()]
    chosen = list(filter_repo_objects(files, ignore_patterns=IGNORE_PATTERNS))
    stage = into / folder.name
    for rel in chosen:
        target = stage / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(folder / rel, target)
    if kind == "critic":
        publishable(stage, drop_policy_path=True)  # on the copy: the source folder stays as it was
    check_publishable(stage, kind, _machine_paths(folder))
    return stage, kind, chosen


def push(
    folder: str | os.PathLike,
    repo_id: str | None = None,
    *,
    to_dir: str | os.PathLike | None = None,
    private: bool = False,
    revision: str | None = None,
    say: Callable[[str], None] = print,
) -> str:
    """Push `folder` to the hub repo `repo_id`, or write what would be pushed to `to_dir`; returns where it went."""
    if (repo_id is None) == (to_dir is None):
        raise QGFError("Give a hub repo id (USER/NAME) or --to-dir DIR, one of the two.")
    dest = Path(to_dir).expanduser() if to_dir is not None else None
    if dest is not None and dest.exists() and (not dest.is_dir() or any(dest.iterdir())):
        raise QGFError(f"{dest} already exists and is not an empty directory; pass a new --to-dir (nothing is written over).")
    if dest is not None:
        dest.parent.mkdir(parents=True, exist_ok=True)  # the stage sits beside the destination: the final move is a rename
    with tempfile.TemporaryDirectory(prefix="qgf-push-", dir=dest.parent if dest is not None else None) as tmp:
        stage, kind, files = stage_for_push(folder, Path(tmp))
        size = sum((stage / f).stat().st_size for f in files)
        say(f"Checked the {kind} folder {folder}: {len(files)} files, {size / 1e6:.1f} MB, strict JSON, a model card, no path of this machine.")
        if dest is not None:
            if dest.exists():
                dest.rmdir()  # empty, checked above
            os.replace(stage, dest)  # whole, or not at all
            return str(dest)
        from huggingface_hub import HfApi
        from huggingface_hub.errors import HfHubHTTPError

        api = HfApi()
        try:
            api.create_repo(repo_id, repo_type="model", private=private, exist_ok=True)
            info = api.upload_folder(folder_path=stage, repo_id=repo_id, repo_type="model", revision=revision,
                                     commit_message=f"qgf push: {kind} {Path(folder).name}")
        except HfHubHTTPError as exc:
            raise QGFError(f"The hub refused the push to {repo_id} ({exc.__class__.__name__}: {str(exc).splitlines()[0]}); check `hf auth whoami`.") from None
        except OSError as exc:  # no network: requests' ConnectionError is an OSError
            raise QGFError(f"Could not reach the hub to push {repo_id} ({type(exc).__name__}); connect, or write the folder locally with --to-dir.") from None
        return str(getattr(info, "commit_url", None) or f"https://huggingface.co/{repo_id}")
