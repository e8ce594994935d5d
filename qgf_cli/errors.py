"""The one place that turns known exceptions into a friendly sentence (None: unknown, re-raise)."""

from __future__ import annotations

import errno
from pathlib import Path

from rich.markup import escape

HDF5_SUFFIXES = (".h5", ".hdf5")

FINISHED_WORK: list[str] = []
"""What a command has finished so far, e.g. "episodes 0-4 in data/recordings/x"; printed on Ctrl-C."""


def note_finished(text: str) -> None:
    """Record what is safely on disk, replacing an earlier note with the same first word (e.g. "episodes")."""
    key = text.split(" ", 1)[0]
    FINISHED_WORK[:] = [t for t in FINISHED_WORK if t.split(" ", 1)[0] != key] + [text]


def _raised_in_h5py(exc: BaseException) -> bool:
    """True when the innermost frame of `exc` is h5py's (its read errors are plain OSErrors without "HDF5")."""
    tb = exc.__traceback__
    last = None
    while tb is not None:
        last = tb
        tb = tb.tb_next
    if last is not None and "h5py" in Path(last.tb_frame.f_code.co_filename).parts:
        return True
    # Re-raised from a DataLoader worker: torch puts the worker's traceback text into the message.
    return 'File "h5py/' in str(exc) or "/h5py/" in str(exc)


def _hdf5_file(exc: BaseException) -> str | None:
    """The .h5 file being read when `exc` was raised: a `path` local or `self.path` in its frames, innermost first."""
    frames = []
    tb = exc.__traceback__
    while tb is not None:
        frames.append(tb.tb_frame)
        tb = tb.tb_next
    for frame in reversed(frames):
        for candidate in (frame.f_locals.get("path"), getattr(frame.f_locals.get("self"), "path", None)):
            if isinstance(candidate, (str, Path)) and str(candidate).endswith(HDF5_SUFFIXES):
                return str(candidate)
    return None


def _hdf5_message(exc: BaseException) -> str:
    reason = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
    where = _hdf5_file(exc)
    what = f"the HDF5 file {where}" if where else "an HDF5 file"
    return (
        f"Could not read {what} ({reason.rstrip('.')}); it is corrupt or truncated: re-create it "
        "(`qgf align` then `qgf extract` for a chunk store)."
    )


def friendly_message(exc: BaseException) -> str | None:
    from qgf_core.errors import QGFError

    if isinstance(exc, QGFError):
        return escape(str(exc))
    if isinstance(exc, FileNotFoundError):
        return escape(f"File not found: {exc.filename or exc}.")
    if isinstance(exc, PermissionError):
        return escape(f"Permission denied: {exc.filename or exc}.")
    if isinstance(exc, OSError) and exc.errno == errno.EROFS:  # a read-only data directory, reached past the checks at the door
        return escape(f"Cannot write {exc.filename or 'a file'}: it is on a read-only file system; pass a --data-dir / --out on a writable disk.")
    name = type(exc).__name__
    if name in {"OfflineModeIsEnabled", "LocalEntryNotFoundError"}:
        return escape(f"Hub access is offline and the model is not in the local cache ({exc}); pass a local checkpoint directory.")
    if type(exc).__module__.startswith("h5py") or (isinstance(exc, OSError) and ("HDF5" in str(exc) or _raised_in_h5py(exc))):
        return escape(_hdf5_message(exc))
    return None
