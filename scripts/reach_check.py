"""Does a policy reach for the bottle? Closest horizontal gripper-to-bottle distance per recorded episode.

Replays each episode's recorded joint states through the simulator's kinematics (the bottle at its
seeded start position) and prints the closest approach within the first N steps, by outcome.

    .venv/bin/python scripts/reach_check.py data/eval-d15/raw/nominal-a data/eval-d15/raw/nominal-b
"""

from __future__ import annotations

import argparse
import glob
import json

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("datasets", nargs="+")
    ap.add_argument("--steps", type=int, default=120, help="look at the first N steps of each episode")
    args = ap.parse_args()
    import pandas as pd
    import pyarrow.parquet as pq

    from qgf_core.sim import BottleToBoxEnv, SimConfig

    env = BottleToBoxEnv(SimConfig())
    rows = []
    for root in args.datasets:
        session = json.load(open(f"{root}/qgf_session.json"))
        files = sorted(glob.glob(f"{root}/data/**/*.parquet", recursive=True))
        frames = pd.concat([pq.read_table(f, columns=["observation.state", "episode_index"]).to_pandas() for f in files])
        for ep in session["episodes"]:
            env.reset(seed=ep["seed"])
            bottle = env.bottle_position().copy()
            states = np.stack(frames[frames.episode_index == ep["episode_index"]]["observation.state"].values)
            closest = np.inf
            for s in states[: args.steps]:
                env.set_joint_positions(s[:7], gripper_closed=bool(s[7] > 0.5))
                closest = min(closest, float(np.linalg.norm(env.grip_position()[:2] - bottle[:2])))
            rows.append((ep["sim_outcome"], closest))
    env.close()
    d = np.array([r[1] for r in rows])
    print(f"{len(rows)} episodes: closest approach median {np.median(d) * 100:.1f} cm, max {d.max() * 100:.1f} cm, "
          f"{int((d < 0.05).sum())} within 5 cm")
    for outcome in ("success", "failure", "timeout"):
        sel = np.array([r[1] for r in rows if r[0] == outcome])
        if len(sel):
            print(f"  {outcome:>8}: {len(sel):3d} episodes, median {np.median(sel) * 100:.1f} cm")


if __name__ == "__main__":
    main()
