"""Files every step writes and reads: atomic publishing, versioned JSON, and the file hash.

Writes (sessions, labels, critics, plots, the chunk store): to a temp file `.<name>.<random>.tmp` beside
the target, then `publish` (ordinary permissions under the umask, `os.replace`). Leftover temp files
of a killed run are removed by the next write of the same target (`remove_stale_temps`). Only a
missing target or a regular file is ever replaced: a device (`/dev/full`), a directory, a symbolic
link or anything else there is refused with one sentence (`check_replaceable`), before the temp file
is made and again just before the rename.

Reads of qgf's own JSON files: `read_versioned_json` checks `format` and `version` and turns a
missing, corrupt, foreign or newer file into one sentence that names it.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import stat
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from qgf_core.errors import QGFError, SchemaMismatch

STALE_AFTER_S = 60.0  # a temp file older than this, and not in use, is a killed run's leftover


_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
          (stat.S_ISFIFO, "a named pipe"), (stat.S_ISSOCK, "a socket"))


def check_replaceable(path: str | os.PathLike) -> None:
    """Refuse (QGFError) a target that exists and is not a regular file: `os.replace` would put our file
    in place of a device node, a symbolic link or an empty directory (run as root: of /dev/full)."""
    path = Path(path)
    try:
        st = os.lstat(path)
    except (FileNotFoundError, NotADirectoryError):  # nothing there (temp_beside says why a folder cannot be made)
        return
    except OSError as exc:
        raise QGFError(f"Cannot write {path}: {exc.strerror.lower()}; pick another path.") from None
    if stat.S_ISREG(st.st_mode):
        return
    if stat.S_ISLNK(st.st_mode):
        # Replacing the link would silently detach the data from where the link points.
        raise QGFError(f"Refusing to write {path}: it is a symbolic link (to {os.readlink(path)}), and qgf only replaces regular "
                       "files; name the file it points to, or remove the link.")
    kind = next((name for test, name in _KINDS if test(st.st_mode)), "not a regular file")
    raise QGFError(f"Refusing to write {path}: it is {kind}, and qgf only replaces regular files; name a file path instead.")


def temp_beside(path: str | os.PathLike) -> Path:
    """A new empty temp file in `path`'s folder (created if needed), named `.<name>.<random>.tmp`.

    Refuses a target that is not a regular file, and a folder that cannot be written, with one sentence."""
    path = Path(path)
    check_replaceable(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:  # read-only file system, permission, full disk, a file where a folder should be
        raise QGFError(f"Cannot create a file in {path.parent} to write {path.name} ({exc.strerror.lower()}); make that folder writable or pick another path.") from None
    os.close(fd)
    return Path(tmp)


def publish(tmp: str | os.PathLike, path: str | os.PathLike) -> None:
    """Rename a finished temp file into place with ordinary permissions (mkstemp makes it 0600).

    Only onto nothing or a regular file (checked again here: the target may have changed since `temp_beside`);
    on a refusal the temp file is removed."""
    try:
        check_replaceable(path)
    except QGFError:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    os.replace(tmp, path)


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike) -> Iterator[Path]:
    """`with atomic_write(p) as tmp:` write `tmp`; on success it replaces `p`, on any error it is removed."""
    path = Path(path)
    tmp = temp_beside(path)
    try:
        yield tmp
        publish(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    remove_stale_temps(path)


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    with atomic_write(path) as tmp, open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def write_json_atomic(path: str | os.PathLike, payload: dict) -> None:
    write_bytes_atomic(path, (json.dumps(payload, indent=2, sort_keys=False) + "\n").encode())


def remove_stale_temps(path: str | os.PathLike, in_use: Callable[[Path], bool] | None = None,
                       older_than_s: float = STALE_AFTER_S) -> list[Path]:
    """Delete leftover `.<name>.*.tmp` files of `path` older than `older_than_s` (and not `in_use`); returns them."""
    path = Path(path)
    removed = []
    now = time.time()
    for tmp in path.parent.glob(f".{path.name}.*.tmp") if path.parent.is_dir() else []:
        with contextlib.suppress(OSError):  # gone meanwhile, or not ours to delete: leave it
            if now - tmp.stat().st_mtime < older_than_s or (in_use is not None and in_use(tmp)):
                continue
            tmp.unlink()
            removed.append(tmp)
    return removed


def read_versioned_json(path: str | os.PathLike, format: str, version: int, *, fix: str, missing: str | None = None) -> dict:
    """A qgf JSON file as a dict, after checking its `format` and `version` fields.

    Each failure is one sentence naming the file: missing (`missing`, else "... does not exist; <fix>."),
    unreadable or corrupt, not a JSON object, another format, a newer version ("upgrade qgf"), an older one.
    `fix` says what to do, e.g. "re-run `qgf train` to write it again".
    """
    path = Path(path)
    if not path.is_file():
        raise QGFError(missing or f"{path} does not exist; {fix}.")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise QGFError(f"{path} is not valid JSON ({exc.msg} at line {exc.lineno}); {fix}.") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise QGFError(f"{path} could not be read ({exc.__class__.__name__}: {exc}); {fix}.") from None
    if not isinstance(data, dict):
        raise SchemaMismatch(f"{path} does not hold a JSON object; {fix}.")
    if data.get("format") != format:
        raise SchemaMismatch(f"{path} is not a {format} file (its format is {data.get('format')!r}); {fix}.")
    found = data.get("version")
    if isinstance(found, int) and found > version:
        raise SchemaMismatch(f"{path} is {format} version {found}, newer than the version {version} this qgf reads; upgrade qgf.")
    if found != version:
        raise SchemaMismatch(f"{path} is {format} version {found!r} but this qgf reads version {version}; {fix}.")
    return data


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    write_bytes_atomic(path, text.encode())


def file_sha256(path: str | os.PathLike, block: int = 1 << 22) -> str:
    """Hex sha256 of a file's bytes, read in blocks: the one hash qgf names files by (policy and critic
    fingerprints are its first 16 digits, a critic records its chunk store's in full)."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(block):
            digest.update(chunk)
    return digest.hexdigest()
