"""What choosing among a scene's sampler draws can be worth: outcomes of scene-repeat sessions, per scene.

    .venv/bin/python scripts/scene_headroom.py data/raw/rep8-a data/raw/rep8-b [--pick 0.714 --pick-random 0.545]

For sessions recorded with `qgf record --scene-repeats K` (K episodes from one scene, each with its own
sampler noise) it prints the scenes, how many had both outcomes (mixed), the success of a random draw
(all episodes) and of the best of the K draws (a scene counts once it succeeded in any draw): the
ceiling of a perfect first-chunk pick among K. With --pick P (a critic's pick success on the mixed
scenes, e.g. `same_obs_pick_success` from `qgf critics --on`) and --pick-random R (a random draw's on the
same scenes, `same_obs_random_success`) it adds what that critic's pick is worth: mixed share x (P - R).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from qgf_core.errors import QGFError
from qgf_core.rollouts.session import read_session


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sessions", nargs="+", type=Path, help="session directories recorded with --scene-repeats K")
    ap.add_argument("--pick", type=float, help="a critic's pick success on the mixed scenes")
    ap.add_argument("--pick-random", type=float, help="a random draw's success on the same mixed scenes")
    args = ap.parse_args()
    scenes = mixed = any_success = episodes = successes = 0
    for root in args.sessions:
        session = read_session(root)
        k = int((session.extra or {}).get("scene_repeats", 1))
        if k < 2:
            raise SystemExit(f"{root} was not recorded with --scene-repeats (no repeated scenes); pass scene-repeat sessions.")
        outcomes = [e.sim_outcome == "success" for e in session.episodes]
        for start in range(0, len(outcomes) - k + 1, k):  # a scene cut short by a stop is left out
            draws = outcomes[start:start + k]
            scenes, episodes, successes = scenes + 1, episodes + k, successes + sum(draws)
            any_success += any(draws)
            mixed += 0 < sum(draws) < k
    if not scenes:
        raise SystemExit("No complete repeated scene in these sessions.")
    random, best = successes / episodes, any_success / scenes
    print(f"{scenes} scenes ({episodes} episodes), {mixed} mixed; random draw {random:.3f}, best of the draws {best:.3f}: "
          f"a perfect pick is worth {100 * (best - random):+.1f} points")
    if args.pick is not None and args.pick_random is not None:
        print(f"a pick of {args.pick:.3f} against {args.pick_random:.3f} on the mixed scenes is worth "
              f"{100 * mixed / scenes * (args.pick - args.pick_random):+.1f} points")


if __name__ == "__main__":
    try:
        main()
    except QGFError as exc:
        raise SystemExit(str(exc)) from None
