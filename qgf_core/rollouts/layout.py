"""What a recording directory holds, by name, and the sentence for a full disk: a leaf module.

Every module that reads or writes a recording (session, labels, recovery, the recorder, the dataset
writer, align, report) takes the file names from here, so they are spelled once, and the no-space
helpers live here rather than in `recovery`, which imports the session and label readers.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

from qgf_core.errors import QGFError

SESSION_FILE = "qgf_session.json"  # rollouts.session: what the session was and its episodes
LABELS_FILE = "qgf_labels.json"  # rollouts.labels: outcome labels and their history
GUIDANCE_FILE = "qgf_guidance.json"  # per-chunk guidance diagnostics of a guided session
INFO = Path("meta") / "info.json"  # lerobot's dataset info
INFO_BACKUP = Path("meta") / "qgf_info_backup.json"  # `RolloutWriter`: info.json as of the last complete episode
STATS = Path("meta") / "stats.json"
TASKS = Path("meta") / "tasks.parquet"
# Everything a qgf recording directory may hold; a directory with anything else is never cleared.
RECORDING_ENTRIES = {"meta", "data", "videos", "images", SESSION_FILE, LABELS_FILE, GUIDANCE_FILE}
NO_SPACE = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG}


def session_path(dataset_dir: Path) -> Path:
    return Path(dataset_dir) / SESSION_FILE


def labels_path(dataset_dir: Path) -> Path:
    return Path(dataset_dir) / LABELS_FILE


def check_dataset_path(root: Path) -> None:
    """Refuse, in one sentence, a dataset directory that cannot be one (a regular file on its path)."""
    root = Path(root)
    for part in (root, *root.parents):
        if part.exists():
            if not part.is_dir():
                where = "is a regular file" if part == root else f"sits under {part}, which is a regular file"
                raise QGFError(f"Cannot record into {root}: it {where}, not a directory; pass a --data-dir / --out that is a directory.")
            return


def is_no_space(exc: BaseException) -> bool:
    return isinstance(exc, OSError) and exc.errno in NO_SPACE


def no_space_error(root: Path, exc: OSError, doing: str) -> QGFError:
    why = "the file size limit was reached" if exc.errno == errno.EFBIG else "no space is left on the disk"
    return QGFError(
        f"Could not {doing} in {root}: {why} ({os.strerror(exc.errno)}); every episode saved before is kept "
        f"and readable, so free some space and continue with `qgf record --out {root} --resume`."
    )
