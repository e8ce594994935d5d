"""Run every benchmark on this machine, one after another, and print their headline figures side by side.

Each benchmark is its own script (see its docstring); this one runs them as subprocesses with short
settings, collects the JSON each writes under benchmarks/results/, and writes benchmarks/results/all.json.

    .venv/bin/python benchmarks/run_all.py            # everything (the full smolvla_base part takes minutes)
    .venv/bin/python benchmarks/run_all.py --quick    # skip the full-size architecture, fewer repetitions
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

from _common import RESULTS, environment, read_result, write_result

HERE = Path(__file__).parent


def run(script: str, *args: str) -> dict | None:
    out = RESULTS / f"{Path(script).stem.removeprefix('bench_')}.json"
    cmd = [sys.executable, str(HERE / script), *args, "--out", str(out)]
    print(f"\n$ {' '.join(cmd[1:])}", flush=True)
    t0 = time.time()
    rc = subprocess.call(cmd)
    print(f"  ({time.time() - t0:.0f} s, exit {rc})", flush=True)
    return read_result(out) if rc == 0 else None


def _get(d, *keys):
    for k in keys:
        if d is None:
            return None
        d = d[k] if isinstance(d, dict) and k in d else (d[k] if isinstance(d, list) and isinstance(k, int) and k < len(d) else None)
    return d


def _fmt(x, unit="", digits=2):
    return "n/a" if x is None else f"{x:.{digits}f}{unit}"


def headline(r: dict) -> list[tuple[str, str]]:
    """The ratios and rates the issues ask for, pulled from each benchmark's JSON."""
    rows = []
    for pol in _get(r, "guidance", "policies") or []:
        rows.append((f"guided / unguided chunk latency, {pol.get('policy')} policy (CPU time)", _fmt(pol.get("ratio_guided_vs_unguided"), "x")))
        rows.append((f"  + unguided reference for diagnostics, {pol.get('policy')}", _fmt(pol.get("ratio_guided_diag_vs_unguided"), "x")))
        for key, val in pol.items():
            if key.startswith("ratio_") and "best" in key:
                rows.append((f"  {key.removeprefix('ratio_')}, {pol.get('policy')}", _fmt(val, "x")))
    rows.append(("simulator control steps/s, expert, 2 cameras", _fmt(_get(r, "sim", "default", "control_steps_per_s"), "", 1)))
    base, guided = _get(r, "record", "summary", "baseline"), _get(r, "record", "summary", "qgf-beta2")
    if base and guided:
        rows.append(("record ms per frame, baseline / guided", f"{base['wall_ms_per_frame']:.1f} / {guided['wall_ms_per_frame']:.1f} ms"))
    rows.append(("align frames/s", _fmt(_get(r, "chunks", "align", "frames_per_s"), "", 1)))
    rows.append(("extract frames/s (tiny policy)", _fmt(_get(r, "chunks", "extract", "frames_per_s"), "", 1)))
    for run in _get(r, "train", "runs") or []:
        for res in run.get("results", []) if isinstance(run.get("results"), list) else []:
            shape = res.get("token_shape") or res.get("tokens")
            rows.append((f"train examples/s, paper critic, tokens {shape}", _fmt(res.get("examples_per_s"), "", 2)))
    for name, res in (_get(r, "serve", "results") or {}).items():
        rows.append((f"serve p50 / p95, {name}", f"{res['p50_ms']:.0f} / {res['p95_ms']:.0f} ms"))
    for row in (_get(r, "save", "rows") or [])[-1:]:
        rows.append((f"episode reopen at {row['episodes']} episodes, cached / lerobot",
                     f"{1000 * row['cached_reopen_s']:.0f} / {1000 * row['lerobot_reopen_s']:.0f} ms"))
    rows.append(("serve guided / frozen p50", _fmt(_get(r, "serve", "ratios", "guided_over_frozen_p50"), "x")))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="skip the full smolvla_base architecture; fewer repetitions")
    args = ap.parse_args()
    results = {
        "environment": environment(),
        "guidance": run("bench_guidance.py", "--reps-tiny", "3" if args.quick else "10", *(["--skip-full"] if args.quick else ["--reps-full", "2"])),
        "sim": run("bench_sim.py", "--episodes", "5" if args.quick else "50", "--compare-episodes", "0" if args.quick else "3"),
        "record": run("bench_record.py", "--episodes", "2" if args.quick else "4"),
        "save": run("bench_save.py", "--episodes", "50" if args.quick else "200", "--every", "50"),
        "chunks": run("bench_chunks.py", "--images", "sim"),
        "train": run("bench_train.py", "--steps", "3" if args.quick else "20", "--threads", "1"),
        "serve": run("bench_serve.py", "--requests", "5" if args.quick else "20"),
    }
    write_result(RESULTS / "all.json", results, quiet=True)
    print("\n==== headline figures, this machine, one run ====")
    for label, value in headline(results):
        print(f"  {label:<58} {value}")
    print(f"\nwritten: {RESULTS / 'all.json'}")


if __name__ == "__main__":
    main()
