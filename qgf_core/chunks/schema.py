"""Schema constants of the chunk store and the one check every reader runs.

Only h5py is needed here; readers call `check_schema(f, path)` right after opening a file.
"""

from __future__ import annotations

import json
from pathlib import Path

from qgf_core.errors import SchemaMismatch

SCHEMA_NAME = "qgf-chunks"
SCHEMA_VERSION = 1
TOKEN_FORM = "connector-unscaled"  # z before SmolVLA's sqrt(hidden) scale; see docs/architecture.md
TRAIN, VAL = 0, 1  # values of /chunks/split and /episodes/split


def check_schema(f, path: str | Path) -> None:
    """Raise SchemaMismatch with one sentence if `f` (an open h5py.File) is not a chunk store we can read."""
    name = f.attrs.get("schema")
    if isinstance(name, bytes):
        name = name.decode()
    if name != SCHEMA_NAME:
        raise SchemaMismatch(f"{path} is not a qgf chunk store (no '{SCHEMA_NAME}' schema attribute); create one with `qgf align`.")
    version = int(f.attrs.get("schema_version", -1))
    if version != SCHEMA_VERSION:
        raise SchemaMismatch(
            f"{path} has chunk-store schema version {version} but this qgf reads version {SCHEMA_VERSION}; "
            "re-run `qgf align` (and `qgf extract`) with this version to rebuild it."
        )
    for group in ("frames", "chunks", "episodes"):
        if group not in f:
            raise SchemaMismatch(f"{path} is missing the /{group} group; the file is incomplete or corrupt, re-run `qgf align`.")


def read_json_attr(obj, key: str, default=None):
    """JSON-encoded attribute (identities, camera lists) -> Python value."""
    value = obj.attrs.get(key)
    if value is None:
        return default
    if isinstance(value, bytes):
        value = value.decode()
    return json.loads(value)
