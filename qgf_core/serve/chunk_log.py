"""Per-chunk serving log (JSONL, one object per line, flushed as written) and the console summary.

A streaming log cannot be renamed into place, so each line is written whole and flushed: an
interrupted server leaves every finished chunk's line intact.

A log that cannot be opened, or whose first line (`start`) cannot be written (/dev/full, a full
disk), is a `QGFError` before anything is served. A write that fails later (the disk fills while
serving) never costs a served chunk: the line is counted as lost, one warning says so, the server
keeps serving, and `lost_lines` / the summary report it at the end.
"""

from __future__ import annotations

import json
import math
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

from qgf_core.errors import QGFError


def _percentile(values: list[float], q: float) -> float:
    if not values:
        return math.nan
    s = sorted(values)
    pos = (len(s) - 1) * q
    lo, hi = math.floor(pos), math.ceil(pos)
    return s[lo] + (s[hi] - s[lo]) * (pos - lo)


def _clean(value: Any) -> Any:
    """NaN/inf are not JSON: write null (and inf beta as the string "inf")."""
    if isinstance(value, float) and not math.isfinite(value):
        return "inf" if value == math.inf else None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    return value


def _plain(value: Any) -> Any:
    """numpy / torch scalars and arrays as JSON numbers and lists; anything else as its text (a line is never lost to a type)."""
    if hasattr(value, "tolist"):
        return _clean(value.tolist())
    return str(value)


class ChunkLog:
    """Appends one JSON line per served chunk and keeps the figures of the summary line."""

    def __init__(self, path: Path | None, warn: Callable[[str], None] | None = None):
        self.path = Path(path) if path is not None else None
        self._file = None
        self.warn = warn or (lambda line: print(line, file=sys.stderr))
        self.lost_lines = 0
        self._starting = False
        self.write_error: str | None = None  # the first failed write, e.g. "[Errno 28] No space left on device"
        if self.path is not None:
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._file = open(self.path, "a", buffering=1)
            except OSError as exc:
                raise QGFError(f"Cannot open the chunk log {self.path} ({exc.strerror or exc}); pass --log-file with a writable path.") from None
        self._lock = threading.Lock()
        self.started = time.perf_counter()
        self.chunks = 0
        self.rejected = 0
        self.total_ms: list[float] = []
        self.policy_ms: list[float] = []
        self.guidance_ms: list[float] = []
        self.q_unguided: list[float] = []
        self.q_guided: list[float] = []
        self.finished: list[float] = []  # perf_counter() when each chunk was done

    def chunk(self, record: dict) -> None:
        with self._lock:
            self.chunks += 1
            self.finished.append(time.perf_counter())
            self.total_ms.append(record["total_ms"])
            self.policy_ms.append(record["policy_ms"])
            self.guidance_ms.append(record["guidance_ms"])
            if record.get("q_unguided") is not None:
                self.q_unguided.append(record["q_unguided"])
            if record.get("q_guided") is not None:
                self.q_guided.append(record["q_guided"])
            self._write({"event": "chunk", "chunk": self.chunks, **record})

    def reject(self, reason: str, client: str) -> None:
        with self._lock:
            self.rejected += 1
            self._write({"event": "rejected", "time": time.time(), "client": client, "reason": reason})

    def event(self, name: str, **fields) -> None:
        with self._lock:
            self._write({"event": name, "time": time.time(), **fields})

    def start(self, **fields) -> None:
        """The "started" line; unlike later lines, failing to write it is a QGFError (nothing is served yet)."""
        with self._lock:
            self._starting = True
            try:
                ok = self._write({"event": "started", "time": time.time(), **fields})
            finally:
                self._starting = False
            if not ok:
                raise QGFError(
                    f"Cannot write the chunk log {self.path} ({self.write_error}); pass --log-file on a disk with free space."
                )

    def _write(self, obj: dict) -> bool:
        """Write one line; False (counted, warned about once) when the disk refuses it."""
        if self.path is None:
            return True
        line = json.dumps(_clean(obj), default=_plain) + "\n"
        try:
            if self._file is None:  # a failed write closed it: try again (the disk may have room now)
                self._file = open(self.path, "a", buffering=1)
                line = "\n" + line  # end the partial line the failed write may have left
            self._file.write(line)
            self._file.flush()
            return True
        except OSError as exc:
            self.lost_lines += 1
            if self.write_error is None:
                self.write_error = f"{exc.strerror or exc}"
                if not self._starting:  # serving already: keep serving, say it once
                    self.warn(
                        f"Warning: the chunk log {self.path} cannot be written ({self.write_error}); serving continues, "
                        "and the lost lines are counted in the summary."
                    )
            if self._file is not None:
                try:  # close drops what the failed write left buffered (and raises about it once more)
                    self._file.close()
                except OSError:
                    pass
                self._file = None
            return False

    def summary(self, window: int | None = None) -> str:
        """E.g. "chunks 20 | 9.8 chunk/s | latency p50 41 ms p95 55 ms (policy 30, guidance 11) | Q 0.41 -> 0.58 | rejected 1"."""
        with self._lock:
            total = self.total_ms[-window:] if window else self.total_ms
            pol = self.policy_ms[-window:] if window else self.policy_ms
            gui = self.guidance_ms[-window:] if window else self.guidance_ms
            # Rate while serving: chunks per second between the window's first and last chunk.
            done = self.finished[-(window + 1):] if window else self.finished
            span = done[-1] - done[0] if len(done) > 1 else 0.0
            parts = [f"chunks {self.chunks}", f"{(len(done) - 1) / span:.2f} chunk/s" if span > 0 else ""]
            if total:
                parts.append(
                    f"latency p50 {_percentile(total, 0.5):.0f} ms p95 {_percentile(total, 0.95):.0f} ms "
                    f"(policy {sum(pol) / len(pol):.0f}, guidance {sum(gui) / len(gui):.0f})"
                )
            qu = self.q_unguided[-window:] if window else self.q_unguided
            qg = self.q_guided[-window:] if window else self.q_guided
            if qg and qu:
                parts.append(f"Q {sum(qu) / len(qu):.3f} -> {sum(qg) / len(qg):.3f}")
            elif qu:
                parts.append(f"Q {sum(qu) / len(qu):.3f}")
            parts.append(f"rejected {self.rejected}")
            if self.lost_lines:
                parts.append(f"log lines lost {self.lost_lines} ({self.write_error})")
            return " | ".join(p for p in parts if p)

    def close(self) -> None:
        with self._lock:
            if self._file is not None:
                try:
                    self._file.close()
                except OSError:  # the last buffered line did not fit on the disk: counted, never a traceback
                    self.lost_lines += 1
                self._file = None
