"""Why can no critic rank the sampler's first chunks? Two simulator-only measurements on a `qgf probe --at start` truth set.

    .venv/bin/python scripts/first_chunk_diagnosis.py --truth docs/results/probe-truth-start-310000.json \
        --chunks data/chunks.h5 --raw data/raw --out data/diagnosis

1. What the first chunk does (after the fact). For every truth state, restore the start, execute each of the
   probe's candidate chunks (regenerated from the seeds, checked by digest) for `replan_every` actions and
   measure the scene: grip-to-bottle distance in xy and height at the chunk's end, how far the bottle was
   pushed. Reported: within-state pair accuracy of each figure over (success, failure) chunk pairs, i.e. how
   well it would rank chunks if a critic could predict it.
2. What could be learned from the critic data if perception were perfect (before the fact). A small classifier
   on the chunk store's first chunks, with privileged inputs: the true bottle position of the scene (from its
   seed) and the forward kinematics of the chunk's joint targets (grip site at steps 10, 20, .., 50) relative
   to it; label: the episode's success. Trained on nested subsets of the training scenes (a learning curve),
   scored on the truth set by the same pair accuracy and by the success of its pick among the N chunks.
   This is an upper reference for a critic that must read the bottle from visual tokens instead.
3. Whether the visual tokens hold the bottle's position: ridge regression from the first frame's tokens z
   (the critic's input) to the true bottle xy, on held-out scenes.

Writes <out>/first_chunk_diagnosis.json and prints a table. Sim-only; needs no GPU (about 5 minutes on one core).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

FK_STEPS = (9, 19, 29, 39, 49)  # steps of the chunk whose joint targets go through forward kinematics


def pair_accuracy(groups: list[tuple[np.ndarray, np.ndarray]]) -> tuple[float, int]:
    """Over every (success, failure) pair of chunks of one state: how often the success scores higher (ties 1/2)."""
    hits, pairs = 0.0, 0
    for score, success in groups:
        win, lose = score[success], score[~success]
        if len(win) and len(lose):
            diff = win[:, None] - lose[None, :]
            hits += float((diff > 0).sum() + 0.5 * (diff == 0).sum())
            pairs += diff.size
    return (hits / pairs if pairs else float("nan")), pairs


def pick_success(groups: list[tuple[np.ndarray, np.ndarray]]) -> float:
    return float(np.mean([success[int(np.argmax(score))] for score, success in groups]))


def truth_chunks(truth: dict, prober, config, tick=lambda: None) -> list[dict]:
    """Per truth state: its candidate chunks (robot units), outcomes, bottle position and the scene after each chunk."""
    from qgf_core.probe.probe import _CHUNK_NOISE, chunk_digest, derive_seed

    env, states = prober.env, []
    for st in truth["states"]:
        obs, _ = env.reset(seed=st["episode_seed"])
        snapshot, bottle = env.get_state(), env.bottle_position()
        actions, _, _ = prober.candidates(prober.observation(obs), config.chunks, derive_seed(config.seed, _CHUNK_NOISE, st["index"]))
        if chunk_digest(actions) != st["chunk_digest"]:
            raise SystemExit(f"state {st['index']}: regenerated chunks differ from the probe's (digest); was it made with another policy?")
        after = []
        for chunk in actions:
            env.set_state(snapshot)
            for action in chunk[: config.replan_every]:
                env.step(action)
            grip, now = env.grip_position(), env.bottle_position()
            after.append({"end_dxy": float(np.linalg.norm(grip[:2] - now[:2])), "end_dz": float(grip[2] - now[2]),
                          "bottle_pushed": float(np.linalg.norm(now - bottle))})
        states.append({"actions": actions, "bottle": bottle, "after": after,
                       "success": np.array([np.mean([r == "success" for r in o]) > 0.5 for o in st["outcomes"]])})  # majority of its rollouts
        tick()
    return states


def store_first_chunks(store: Path, raw: list[Path], policy, env) -> dict:
    """First chunks of the chunk store (robot units), their scene's bottle position, outcome, split and scene seed."""
    import torch

    from qgf_core.chunks.store import open_store

    with open_store(store) as chunk_store:  # schema-checked; one sentence if it is not a chunk store
        f = chunk_store.f
        frame = f["chunks/frame"][:]
        first = np.flatnonzero(f["frames/frame_index"][:][frame] == 0)
        episode = f["chunks/episode"][:][first]
        split = f["chunks/split"][:][first]
        normalized = f["chunks/actions"][first]
        tokens = chunk_store.tokens(frame[first]).astype(np.float32) if chunk_store.has_tokens else None  # per /frames row
        names = [n.decode() if isinstance(n, bytes) else n for n in f["episodes/dataset"][:]]
        indices = f["episodes/episode_index"][:]
        outcomes = [o.decode() if isinstance(o, bytes) else o for o in f["episodes/outcome"][:]]
    from qgf_core.rollouts.layout import SESSION_FILE
    from qgf_core.rollouts.session import read_session

    seeds: dict[str, dict[int, int]] = {}
    for name in sorted(set(names)):
        root = next((r / name for r in raw if (r / name / SESSION_FILE).exists()), None)
        if root is None:
            raise SystemExit(f"session {name!r} of the chunk store is in none of --raw {[str(r) for r in raw]}")
        seeds[name] = {e.episode_index: e.seed for e in read_session(root).episodes}
    scene = np.array([seeds[names[e]][int(indices[e])] for e in episode])
    bottle_of: dict[int, np.ndarray] = {}
    for s in np.unique(scene):  # a repeated scene is reset once
        env.reset(seed=int(s))
        bottle_of[int(s)] = env.bottle_position()
    bottles = [bottle_of[int(s)] for s in scene]
    actions = policy.unnormalize_actions(torch.from_numpy(normalized)).numpy()
    return {"actions": actions, "bottle": np.array(bottles), "success": np.array([outcomes[e] == "success" for e in episode]),
            "split": split, "scene": scene, "tokens": tokens}


def token_perception(tokens: np.ndarray, bottle_xy: np.ndarray, scene: np.ndarray, held_out: int = 60) -> dict:
    """Ridge regression tokens -> bottle xy, one row per scene, `held_out` scenes scored (median error, cm)."""
    _, first_of_scene = np.unique(scene, return_index=True)
    x, y = tokens[first_of_scene].reshape(len(first_of_scene), -1), bottle_xy[first_of_scene]
    order = np.random.default_rng(0).permutation(len(x))
    test, train = order[:held_out], order[held_out:]
    mu, sd = x[train].mean(0), x[train].std(0) + 1e-6
    x = (x - mu) / sd
    out = {"scenes_train": int(len(train)), "scenes_test": int(len(test)),
           "error_cm_predicting_mean": float(np.median(np.linalg.norm(y[test] - y[train].mean(0), axis=1)) * 100)}
    for lam in (10.0, 100.0, 1000.0):
        a = x[train]
        w = np.linalg.solve(a.T @ a + lam * np.eye(a.shape[1]), a.T @ (y[train] - y[train].mean(0)))
        err = np.linalg.norm(x[test] @ w + y[train].mean(0) - y[test], axis=1) * 100
        out[f"ridge_{lam:g}_median_error_cm"] = float(np.median(err))
    return out


def kinematic_features(env, actions: np.ndarray, bottle: np.ndarray) -> np.ndarray:
    """Grip-site position of the chunk's joint targets (MuJoCo forward kinematics) minus the bottle position."""
    out = np.zeros((len(actions), len(FK_STEPS), 3), np.float32)
    for n, chunk in enumerate(actions):
        for j, step in enumerate(FK_STEPS):
            env.set_joint_positions(chunk[step, :7])
            out[n, j] = env.grip_position() - bottle[n]
    return out.reshape(len(actions), -1)


def train_classifier(x: np.ndarray, y: np.ndarray, seed: int, steps: int = 3000):
    import torch

    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], 64), torch.nn.GELU(), torch.nn.Linear(64, 64), torch.nn.GELU(), torch.nn.Linear(64, 1))
    opt = torch.optim.AdamW(net.parameters(), 1e-3, weight_decay=1e-2)
    xt, yt = torch.from_numpy(x), torch.from_numpy(y.astype(np.float32))
    generator = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        i = torch.randint(0, len(xt), (64,), generator=generator)
        loss = torch.nn.functional.binary_cross_entropy_with_logits(net(xt[i]).squeeze(-1), yt[i])
        opt.zero_grad()
        loss.backward()
        opt.step()
    return lambda q: net(torch.from_numpy(q)).squeeze(-1).detach().numpy()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--truth", type=Path, required=True, help="a finished `qgf probe --at start` JSON")
    ap.add_argument("--chunks", type=Path, required=True, help="chunk store (qgf align) whose first chunks train the classifier")
    ap.add_argument("--raw", type=Path, nargs="+", required=True, help="folders holding the store's recording sessions (for scene seeds)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seeds", type=int, default=5, help="classifier seeds per training-set size")
    args = ap.parse_args()

    from qgf_core.policy.loading import load_policy
    from qgf_core.probe.configuration_probe import ProbeConfig
    from qgf_core.probe.probe import Prober, plan_states, read_probe_result

    from qgf_core.chunks.store import open_store

    truth = read_probe_result(args.truth)
    open_store(args.chunks).close()  # a bad store fails now, not after the truth chunks
    config = ProbeConfig(**{k: v for k, v in truth["config"].items() if k in ProbeConfig.__dataclass_fields__})
    if config.at != "start" or config.session is not None:
        raise SystemExit(f"{args.truth} is not a probe of fresh start states (--at start --seed); this diagnosis needs one.")
    policy = load_policy(config.policy)
    setup, _ = plan_states(config)  # the probe's own setup for fresh seeded states
    prober = Prober(config, setup, policy=policy)
    from qgf_core.progress import progress

    with progress() as bar:
        task = bar.add_task("truth chunks", total=len(truth["states"]), info="")
        states = truth_chunks(truth, prober, config, tick=lambda: bar.advance(task))
    report: dict = {"truth": str(args.truth), "states": len(states),
                    "states_with_both_outcomes": int(sum(s["success"].any() and not s["success"].all() for s in states)),
                    "random_pick": float(np.mean([s["success"].mean() for s in states])),
                    "oracle_pick": float(np.mean([s["success"].any() for s in states]))}
    after = {}
    for key in ("end_dxy", "end_dz", "bottle_pushed"):  # smaller is better for each
        groups = [(-np.array([a[key] for a in s["after"]]), s["success"]) for s in states]
        acc, pairs = pair_accuracy(groups)
        after[key] = {"pair_accuracy": acc, "pick": pick_success(groups), "pairs": pairs,
                      "mean_success": float(np.mean([a[key] for s in states for a, ok in zip(s["after"], s["success"]) if ok])),
                      "mean_failure": float(np.mean([a[key] for s in states for a, ok in zip(s["after"], s["success"]) if not ok]))}
    report["after_the_chunk"] = after

    data = store_first_chunks(args.chunks, args.raw, policy, prober.env)
    x = kinematic_features(prober.env, data["actions"], data["bottle"])
    xt_states = [kinematic_features(prober.env, s["actions"], np.repeat(s["bottle"][None], len(s["actions"]), 0)) for s in states]
    mu, sd = x.mean(0), x.std(0) + 1e-6
    x = ((x - mu) / sd).astype(np.float32)
    xt_states = [((q - mu) / sd).astype(np.float32) for q in xt_states]
    train = data["split"] == 0
    scenes = np.random.default_rng(0).permutation(np.unique(data["scene"][train]))
    curve = []
    bar = progress()
    bar.start()
    fits = bar.add_task("classifiers", total=3 * args.seeds, info="")
    for fraction in (0.25, 0.5, 1.0):
        keep = set(scenes[: max(1, int(round(len(scenes) * fraction)))].tolist())
        rows = train & np.isin(data["scene"], list(keep))
        runs = []
        for seed in range(args.seeds):
            score = train_classifier(x[rows], data["success"][rows], seed)
            groups = [(score(q), s["success"]) for q, s in zip(xt_states, states)]
            runs.append({"pair_accuracy": pair_accuracy(groups)[0], "pick": pick_success(groups)})
            bar.advance(fits)
        curve.append({"scenes": len(keep), "first_chunks": int(rows.sum()), "scenes_with_both_outcomes":
                      int(sum(data["success"][data["scene"] == s].any() and not data["success"][data["scene"] == s].all() for s in keep)),
                      "pair_accuracy_mean": float(np.mean([r["pair_accuracy"] for r in runs])),
                      "pair_accuracy_std": float(np.std([r["pair_accuracy"] for r in runs])),
                      "pick_mean": float(np.mean([r["pick"] for r in runs])), "runs": runs})
    if data["tokens"] is not None:
        report["token_perception"] = token_perception(data["tokens"], data["bottle"][:, :2], data["scene"])
    bar.stop()
    report["privileged_kinematic_classifier"] = {"chunk_store": str(args.chunks), "fk_steps": [s + 1 for s in FK_STEPS], "curve": curve}

    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "first_chunk_diagnosis.json").write_text(json.dumps(report, indent=1))
    print(f"{report['states']} truth states ({report['states_with_both_outcomes']} with both outcomes): "
          f"random pick {report['random_pick']:.3f}, oracle {report['oracle_pick']:.3f}")
    print("after the chunk (simulated), smaller is better:")
    for key, r in after.items():
        print(f"  {key:14s} pair accuracy {r['pair_accuracy']:.3f} over {r['pairs']} pairs, pick {r['pick']:.3f} "
              f"(mean: success {r['mean_success'] * 100:.1f} cm, failure {r['mean_failure'] * 100:.1f} cm)")
    print("privileged kinematic classifier (true bottle + FK of the chunk), trained on the store's first chunks:")
    for c in curve:
        print(f"  {c['scenes']:4d} scenes ({c['scenes_with_both_outcomes']} with both outcomes), {c['first_chunks']:5d} first chunks: "
              f"pair accuracy {c['pair_accuracy_mean']:.3f} +- {c['pair_accuracy_std']:.3f}, pick {c['pick_mean']:.3f}")
    if "token_perception" in report:
        t = report["token_perception"]
        print(f"visual tokens -> bottle xy (ridge, {t['scenes_test']} held-out scenes): median error "
              f"{min(v for k, v in t.items() if k.startswith('ridge')):.2f} cm (predicting the mean: {t['error_cm_predicting_mean']:.2f} cm)")
    print(f"-> {args.out / 'first_chunk_diagnosis.json'}")


if __name__ == "__main__":
    from qgf_core.errors import QGFError

    try:
        main()
    except QGFError as exc:  # a bad --truth / --chunks file: one sentence, no traceback
        raise SystemExit(f"Error: {exc}") from None
