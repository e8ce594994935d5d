"""The one place that turns known exceptions into a friendly sentence (None: unknown, re-raise)."""

from __future__ import annotations

from rich.markup import escape


def friendly_message(exc: BaseException) -> str | None:
    from qgf_core.errors import QGFError

    if isinstance(exc, QGFError):
        return escape(str(exc))
    if isinstance(exc, FileNotFoundError):
        return escape(f"File not found: {exc.filename or exc}.")
    if isinstance(exc, PermissionError):
        return escape(f"Permission denied: {exc.filename or exc}.")
    name = type(exc).__name__
    if name in {"OfflineModeIsEnabled", "LocalEntryNotFoundError"}:
        return escape(f"Hub access is offline and the model is not in the local cache ({exc}); pass a local checkpoint directory.")
    if type(exc).__module__.startswith("h5py") or (isinstance(exc, OSError) and "HDF5" in str(exc)):
        return escape(f"Could not read the HDF5 file: {exc}.")
    return None
