"""What every benchmark shares: the repository on sys.path, argument basics, the environment, JSON output.

    from _common import environment, parser, set_threads, write_result   # benchmarks/ is sys.path[0]

    ap = parser(__doc__, "chunks", threads=1, device="cpu")    # --out results/chunks.json, --threads, --device
    args = ap.parse_args()
    set_threads(args.threads)
    ...
    write_result(args.out, {"benchmark": "chunks", "environment": environment(args.device), ...})

Importing this module puts the repository (and tests/, for the shared factories) on sys.path and
sets HF_HUB_OFFLINE=1 unless already set: benchmarks never reach the network.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"

for _path in (REPO / "tests", REPO):
    if str(_path) not in sys.path:
        sys.path.insert(0, str(_path))
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def parser(doc: str, name: str, *, threads: int | None | bool = False, device: str | None = None) -> argparse.ArgumentParser:
    """An ArgumentParser with the docstring as help, `--out` (default results/<name>.json) and, when asked, --threads / --device.

    `threads`: the default of --threads (None: torch's own choice); False leaves the option out.
    """
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=RESULTS / f"{name}.json", help="where the JSON result goes")
    if threads is not False:
        ap.add_argument("--threads", type=int, default=threads,
                        help="torch CPU threads" + (" (default: torch's own choice)" if threads is None else ""))
    if device is not None:
        ap.add_argument("--device", default=device, help="torch device: cpu, cuda or auto")
    return ap


def set_threads(threads: int | None) -> None:
    if threads:
        import torch

        torch.set_num_threads(threads)


def environment(device: str | None = None) -> dict:
    """Where and with what the figures were measured: versions, CPU, threads, load, device, git commit."""
    env = {
        "measured_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "python": platform.python_version(),
        "git_commit": _git("rev-parse", "--short", "HEAD"),
        "git_dirty": bool(_git("status", "--porcelain", "--untracked-files=no")),
        "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS"),
    }
    for dist in ("qgf", "torch", "lerobot", "mujoco", "h5py", "numpy"):  # installed versions, nothing imported
        try:
            env[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            env[dist] = None
    if "torch" in sys.modules:  # imported by the benchmark: its thread count and device are part of the setup
        torch = sys.modules["torch"]
        env["torch_threads"] = torch.get_num_threads()
        if device is not None:
            env["device"] = device
            env["cuda_device"] = torch.cuda.get_device_name(0) if device != "cpu" and torch.cuda.is_available() else None
    return env


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def _jsonable(value):
    if hasattr(value, "item"):  # numpy scalars
        return value.item()
    if hasattr(value, "tolist"):
        return value.tolist()
    return str(value)


def write_result(out: str | os.PathLike, payload: dict, *, quiet: bool = False) -> Path:
    """Write `payload` as indented JSON to `out`, atomically (a half-written file never replaces a result)."""
    from qgf_core.files import write_bytes_atomic

    out = Path(out)
    write_bytes_atomic(out, (json.dumps(payload, indent=2, default=_jsonable) + "\n").encode())
    if not quiet:
        print(f"wrote {out}", file=sys.stderr)
    return out


def read_result(path: str | os.PathLike) -> dict | None:
    """A result written earlier, or None when there is none (or it is not JSON)."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError):
        return None
