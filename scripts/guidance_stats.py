"""What did guidance do? Summarise the per-chunk diagnostics (qgf_guidance.json) of guided sessions.

    .venv/bin/python scripts/guidance_stats.py data/paper/raw/qgf-beta2-a data/paper/raw/qgf-beta2-b
Prints chunks, Q before/after guidance (mean and the mean improvement), the critic's gradient norm per
flow step, how often clipping fired, and the applied velocity correction.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("datasets", nargs="+", type=Path)
    args = ap.parse_args()
    qu, qg, gn, clipped, corr, betas = [], [], [], [], [], set()
    for root in args.datasets:
        log = json.loads((root / "qgf_guidance.json").read_text())
        for chunks in log["episodes"].values():
            for c in chunks:
                if not c.get("guided"):
                    continue
                betas.add(c["beta"])
                qu.append(np.mean(c["q_unguided"]))
                qg.append(np.mean(c["q_guided"]))
                gn.extend(np.asarray(c["grad_norm"], dtype=float).ravel())
                clipped.extend(np.asarray(c["clipped"], dtype=bool).ravel())
                corr.extend(np.asarray(c["correction_norm"], dtype=float).ravel())
    qu, qg, gn, corr = map(np.asarray, (qu, qg, gn, corr))
    gn = gn[np.isfinite(gn)]
    print(f"guided chunks: {len(qu)} (beta {sorted(betas)})")
    print(f"Q unguided mean {qu.mean():.4f}, guided mean {qg.mean():.4f}, improvement per chunk mean {np.mean(qg - qu):.5f} "
          f"(median {np.median(qg - qu):.5f}, > 0 in {np.mean(qg > qu) * 100:.0f}% of chunks)")
    print(f"critic gradient norm per flow step: median {np.median(gn):.4f}, 95th pct {np.percentile(gn, 95):.4f}, max {gn.max():.4f}; "
          f"clipping fired in {np.mean(clipped) * 100:.1f}% of steps")
    print(f"applied velocity correction norm per step: median {np.median(corr):.4f} (over the 50 x 8 chunk)")


if __name__ == "__main__":
    main()
