"""Per-chunk serving log (JSONL, one object per line, flushed as written) and the console summary.

A streaming log cannot be renamed into place, so each line is written whole and flushed: an
interrupted server leaves every finished chunk's line intact.
"""

from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path
from typing import Any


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


class ChunkLog:
    """Appends one JSON line per served chunk and keeps the figures of the summary line."""

    def __init__(self, path: Path | None):
        self.path = Path(path) if path is not None else None
        self._file = None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "a", buffering=1)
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

    def _write(self, obj: dict) -> None:
        if self._file is not None:
            self._file.write(json.dumps(_clean(obj)) + "\n")
            self._file.flush()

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
            return " | ".join(p for p in parts if p)

    def close(self) -> None:
        with self._lock:
            if self._file is not None:
                self._file.close()
                self._file = None
