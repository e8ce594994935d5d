"""Run every benchmark on this machine, one after another, and print their headline figures side by side.

Each benchmark is its own script (see its docstring); this one runs them as subprocesses with short
settings, collects the JSON each writes under benchmarks/results/, and writes benchmarks/results/all.json.

    .venv/bin/python benchmarks/run_all.py            # everything (the full smolvla_base part takes minutes)
    .venv/bin/python benchmarks/run_all.py --quick    # skip the full-size architecture, fewer repetitions
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).parent
RESULTS = HERE / "results"


def run(script: str, *args: str) -> dict | None:
    out = RESULTS / f"{Path(script).stem.removeprefix('bench_')}.json"
    cmd = [sys.executable, str(HERE / script), *args, "--out", str(out)]
    print(f"\n$ {' '.join(cmd[1:])}", flush=True)
    t0 = time.time()
    rc = subprocess.call(cmd)
    print(f"  ({time.time() - t0:.0f} s, exit {rc})", flush=True)
    return json.loads(out.read_text()) if rc == 0 and out.exists() else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="skip the full smolvla_base architecture; fewer repetitions")
    args = ap.parse_args()
    RESULTS.mkdir(parents=True, exist_ok=True)
    results = {
        "machine": {"platform": platform.platform(), "python": platform.python_version(), "processor": platform.processor()},
        "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "guidance": run("bench_guidance.py", "--reps-tiny", "3" if args.quick else "10", *(["--skip-full"] if args.quick else ["--reps-full", "2"])),
        "sim": run("bench_sim.py", "--episodes", "5" if args.quick else "50", "--compare-episodes", "0" if args.quick else "3"),
        "record": run("bench_record.py", "--episodes", "2" if args.quick else "4"),
        "chunks": run("bench_chunks.py", "--images", "sim"),
        "train": run("bench_train.py", "--steps", "3" if args.quick else "20", "--threads", "1"),
        "serve": run("bench_serve.py", "--requests", "5" if args.quick else "20"),
    }
    (RESULTS / "all.json").write_text(json.dumps(results, indent=2) + "\n")
    print("\n==== summary (each script printed its own table above) ====")
    for name, value in results.items():
        if isinstance(value, dict) and name not in ("machine",):
            keys = ", ".join(list(value)[:8])
            print(f"{name:>9}: {keys}")
        elif value is None:
            print(f"{name:>9}: FAILED (see its output above)")
    print(f"\nwritten: {RESULTS / 'all.json'}")


if __name__ == "__main__":
    main()
