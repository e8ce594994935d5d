"""`qgf report`: the paper's counts reproduce, every format agrees, nothing is silently dropped.

Datasets here are just `qgf_session.json` + `qgf_labels.json` (all that report reads), written with
the real session/label writers.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
from scipy.stats import binomtest, fisher_exact

from qgf_core.errors import QGFError
from qgf_core.report import collect_report, parse_episode_filter, render
from qgf_core.report.stats import fisher_comparison, wilson_interval
from qgf_core.rollouts.labels import Label, write_labels
from qgf_core.rollouts.session import EpisodeRecord, Session, write_session

REPO = Path(__file__).resolve().parents[1]


def make_dataset(root: Path, name: str, condition: str, outcomes: list[str | None], durations: list[float] | None = None) -> Path:
    """A dataset dir with one episode per outcome; None = recorded but not labelled."""
    d = root / "raw" / name
    d.mkdir(parents=True)
    durations = durations or [20.0 + i for i in range(len(outcomes))]
    eps = [EpisodeRecord(episode_index=i, seed=i, duration_s=durations[i], steps=10) for i in range(len(outcomes))]
    write_session(d, Session(condition=condition, policy={"name": "p", "path": "p", "fingerprint": "0" * 16}, episodes=eps))
    labels = {i: Label(o, "operator", "2026-01-01T00:00:00+00:00") for i, o in enumerate(outcomes) if o is not None}
    write_labels(d, labels)
    return d


def paper_main(root: Path) -> None:
    # Table "real_results": frozen 19/40 (13 timeouts), QGF beta=2 34/40 (3 timeouts).
    make_dataset(root, "frozen", "baseline", ["success"] * 19 + ["timeout"] * 13 + ["failure"] * 8)
    make_dataset(root, "guided", "qgf-beta2", ["failure"] * 3 + ["success"] * 34 + ["timeout"] * 3)


def hand_wilson(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half


def hand_fisher_greater(k: int, n: int, k_ref: int, n_ref: int) -> float:
    """P(X >= k) for X hypergeometric: the first row's successes given the table's margins."""
    total_success = k + k_ref
    denom = math.comb(n + n_ref, total_success)
    return sum(math.comb(n, x) * math.comb(n_ref, total_success - x) for x in range(k, min(n, total_success) + 1)) / denom


def by_condition(report):
    return {t.condition: t for t in report.conditions}


def test_paper_main_table_reproduces(tmp_path):
    paper_main(tmp_path)
    report = collect_report(data_dir=tmp_path)
    t = by_condition(report)
    assert (t["baseline"].successes, t["baseline"].episodes, t["baseline"].timeouts) == (19, 40, 13)
    assert (t["qgf-beta2"].successes, t["qgf-beta2"].episodes, t["qgf-beta2"].timeouts) == (34, 40, 3)
    assert t["baseline"].rate == pytest.approx(0.475) and t["qgf-beta2"].rate == pytest.approx(0.85)
    md = render(report, "markdown")
    assert "19/40 (47.5%)" in md and "34/40 (85.0%)" in md and "+37.5 pp" in md

    for cond, (k, n) in {"baseline": (19, 40), "qgf-beta2": (34, 40)}.items():
        ci = binomtest(k, n).proportion_ci(method="wilson")
        assert t[cond].interval == pytest.approx((ci.low, ci.high), abs=1e-12)
        assert t[cond].interval == pytest.approx(hand_wilson(k, n), abs=1e-9)

    (comp,) = report.comparisons
    assert comp.difference == pytest.approx(0.375)
    table = [[34, 6], [19, 21]]
    assert comp.p_two_sided == pytest.approx(fisher_exact(table).pvalue, rel=1e-12)
    assert comp.p_one_sided == pytest.approx(fisher_exact(table, alternative="greater").pvalue, rel=1e-12)
    assert comp.p_one_sided == pytest.approx(hand_fisher_greater(34, 40, 19, 40), rel=1e-9)
    assert comp.p_one_sided < 0.001  # significant in the direction the paper claims


def test_paper_distractor_table_reproduces(tmp_path):
    make_dataset(tmp_path, "tape_frozen", "tape-frozen", ["failure"] * 8 + ["timeout"] * 3)
    make_dataset(tmp_path, "tape_qgf", "tape-qgf", ["success", "failure"] * 6)
    report = collect_report(data_dir=tmp_path, baseline="tape-frozen")
    t = by_condition(report)
    text = render(report, "table")
    assert "0/11 (0.0%)" in text and "6/12 (50.0%)" in text
    ci = binomtest(0, 11).proportion_ci(method="wilson")
    assert t["tape-frozen"].interval == pytest.approx((ci.low, ci.high), abs=1e-12)
    assert t["tape-frozen"].interval[0] == 0.0  # Wilson never goes below 0, unlike the normal approximation
    (comp,) = report.comparisons
    assert comp.p_two_sided == pytest.approx(fisher_exact([[6, 6], [0, 11]]).pvalue, rel=1e-12)
    assert comp.p_one_sided == pytest.approx(fisher_exact([[6, 6], [0, 11]], alternative="greater").pvalue, rel=1e-12)
    assert comp.p_one_sided == pytest.approx(hand_fisher_greater(6, 12, 0, 11), rel=1e-9)
    assert math.isinf(comp.odds_ratio)


def _table_rows(text: str) -> dict[str, list[str]]:
    rows = {}
    for line in text.splitlines():
        if line.startswith("│"):
            cells = [c.strip() for c in line.strip("│").split("│")]
            rows[cells[0].removesuffix(" (ref)")] = cells
    return rows


def test_json_parses_and_agrees_with_table_csv_and_latex(tmp_path):
    paper_main(tmp_path)
    make_dataset(tmp_path, "tape", "tape-distractor", ["success", "timeout", None, "failure"])
    report = collect_report(data_dir=tmp_path)
    payload = json.loads(render(report, "json"))
    rows = _table_rows(render(report, "table"))
    csv_rows = {r["condition"]: r for r in csv.DictReader(io.StringIO(render(report, "csv")))}
    latex = render(report, "latex")
    assert payload["baseline"] == "baseline" and len(payload["conditions"]) == 3 == len(rows) == len(csv_rows)
    for c in payload["conditions"]:
        cells = rows[c["condition"]]
        assert cells[1] == f"{c['successes']}/{c['episodes']} ({100 * c['success_rate']:.1f}%)"
        assert cells[2] == f"[{100 * c['ci_low']:.1f}%, {100 * c['ci_high']:.1f}%]"
        assert cells[3] == f"{c['timeouts']}/{c['episodes']}"
        assert cells[5] == f"{c['mean_duration_s']:.1f}"
        assert cells[6] == str(c["unlabelled"])
        if not c["is_baseline"]:
            assert cells[8] == f"{c['p_one_sided']:.3g}" and cells[9] == f"{c['p_two_sided']:.3g}"
            assert float(csv_rows[c["condition"]]["p_two_sided"]) == c["p_two_sided"]
        assert int(csv_rows[c["condition"]]["successes"]) == c["successes"]
        assert f"{c['successes']}/{c['episodes']} ({100 * c['success_rate']:.1f}\\%)" in latex
    tape = next(c for c in payload["conditions"] if c["condition"] == "tape-distractor")
    assert tape["episodes"] == 3 and tape["unlabelled_episodes"] == ["tape#2"]
    assert tape["mean_duration_s"] == pytest.approx((20 + 21 + 23) / 3)  # the unlabelled episode's duration is not in it


def test_zero_episode_conditions_and_unlabelled_are_reported(tmp_path):
    paper_main(tmp_path)
    make_dataset(tmp_path, "pending", "tape-qgf", [None, None, None])  # recorded, nobody labelled yet
    make_dataset(tmp_path, "empty", "tape-frozen", [])  # a session with no finished episode
    (tmp_path / "raw" / "stray").mkdir()  # not a qgf dataset: skipped, and said so
    report = collect_report(data_dir=tmp_path)
    t = by_condition(report)
    assert t["tape-qgf"].episodes == 0 and [str(r) for r in t["tape-qgf"].unlabelled] == ["pending#0", "pending#1", "pending#2"]
    assert t["tape-frozen"].episodes == 0 and t["tape-frozen"].datasets == ["empty"]
    comp = {c.condition: c for c in report.comparisons}
    assert math.isnan(comp["tape-qgf"].p_two_sided)
    for fmt in ("table", "markdown", "latex"):
        text = render(report, fmt)
        assert "tape-qgf" in text and "tape-frozen" in text and "0/0 (n/a)" in text
        assert "pending: 0-2" in text and "stray" in text
    payload = json.loads(render(report, "json"))  # NaN-free: allow_nan=False would have raised
    assert payload["unlabelled_episodes"] == ["pending#0", "pending#1", "pending#2"]
    zero = [c for c in payload["conditions"] if c["episodes"] == 0]
    assert {c["condition"] for c in zero} == {"tape-qgf", "tape-frozen"} and all(c["success_rate"] is None for c in zero)


def test_missing_baseline_is_a_visible_zero_row(tmp_path):
    paper_main(tmp_path)
    report = collect_report(data_dir=tmp_path, baseline="frozen-smolvla")
    assert report.conditions[0].condition == "frozen-smolvla" and report.conditions[0].episodes == 0
    assert any("frozen-smolvla" in n and "baseline" in n for n in report.notes)
    assert all(math.isnan(c.p_one_sided) for c in report.comparisons)


def test_episode_windows(tmp_path):
    assert parse_episode_filter("118-157")[0] == set(range(118, 158))
    assert parse_episode_filter("3,5, 10-12") == ({3, 5, 10, 11, 12}, {})
    assert parse_episode_filter("a:1-2;b:5 7") == ({7}, {"a": {1, 2}, "b": {5}})
    for bad in ("9-3", "x-1", "1..4", ","):
        with pytest.raises(QGFError):
            parse_episode_filter(bad)

    make_dataset(tmp_path, "a", "baseline", ["success"] * 5 + ["failure"] * 5)
    make_dataset(tmp_path, "b", "baseline", ["failure"] * 5 + ["success"] * 5)
    make_dataset(tmp_path, "c", "qgf", ["success"] * 10)
    # a plain window applies to each dataset's own indices: a and b both give episodes 0-4
    t = by_condition(collect_report(data_dir=tmp_path, episodes="0-4"))
    assert (t["baseline"].successes, t["baseline"].episodes, t["qgf"].episodes) == (5, 10, 5)
    # per-dataset windows; the plain window covers the datasets not named
    report = collect_report(data_dir=tmp_path, episodes="a:0-1;b:9 0-2")
    t = by_condition(report)
    assert (t["baseline"].successes, t["baseline"].episodes, t["qgf"].episodes) == (3, 3, 3)
    assert report.excluded_by_filter == 30 - 6
    # restricting by dataset: name them
    t = by_condition(collect_report(["b", str(tmp_path / "raw" / "c")], data_dir=tmp_path))
    assert t["baseline"].datasets == ["b"] and t["qgf"].datasets == ["c"]
    with pytest.raises(QGFError, match="zz"):
        collect_report(data_dir=tmp_path, episodes="zz:1-3")
    with pytest.raises(QGFError, match="nope"):
        collect_report(["nope"], data_dir=tmp_path)


def test_stats_helpers_edge_cases():
    assert all(math.isnan(x) for x in wilson_interval(0, 0))
    assert wilson_interval(40, 40)[1] == pytest.approx(1.0)
    f = fisher_comparison(19, 40, 19, 40)
    assert f.difference == 0 and f.p_two_sided == pytest.approx(1.0)


def test_plot_is_written_atomically(tmp_path):
    import matplotlib.image

    paper_main(tmp_path)
    out = tmp_path / "figs" / "report.png"
    from qgf_core.report.plot import plot_report

    plot_report(collect_report(data_dir=tmp_path), out)
    img = matplotlib.image.imread(out)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 200
    assert [p.name for p in out.parent.iterdir()] == ["report.png"]  # no temp file left behind
    with pytest.raises(QGFError, match="png"):
        plot_report(collect_report(data_dir=tmp_path), tmp_path / "r.pdf")


def test_cli_json_and_one_line_error(tmp_path):
    paper_main(tmp_path)
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    ok = subprocess.run([sys.executable, "-m", "qgf_cli.main", "report", "--data-dir", str(tmp_path), "--format", "json",
                         "--plot", str(tmp_path / "r.png")], capture_output=True, text=True, cwd=REPO, env=env, timeout=300)
    assert ok.returncode == 0, ok.stderr
    payload = json.loads(ok.stdout)
    assert [c["successes"] for c in payload["conditions"]] == [19, 34] and (tmp_path / "r.png").exists()
    bad = subprocess.run([sys.executable, "-m", "qgf_cli.main", "report", "--data-dir", str(tmp_path), "--episodes", "9-3"],
                         capture_output=True, text=True, cwd=REPO, env=env, timeout=300)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr and "runs backwards" in bad.stderr


# --- McNemar's paired test -----------------------------------------------------------------------


def make_seeded(root: Path, name: str, condition: str, outcomes: list[str], first_seed: int) -> Path:
    """Like make_dataset, with the simulator's per-episode seeds first_seed + i (as `qgf record --seed` stores them)."""
    d = root / "raw" / name
    d.mkdir(parents=True)
    eps = [EpisodeRecord(episode_index=i, seed=first_seed + i, duration_s=10.0, steps=150) for i in range(len(outcomes))]
    write_session(d, Session(condition=condition, policy={"name": "p", "path": "p", "fingerprint": "0" * 16}, seed=first_seed, episodes=eps))
    write_labels(d, {i: Label(o, "simulator", "2026-01-01T00:00:00+00:00") for i, o in enumerate(outcomes)})
    return d


def hand_mcnemar_greater(better: int, worse: int) -> float:
    n = better + worse
    return sum(math.comb(n, k) for k in range(better, n + 1)) / 2**n


def test_mcnemar_on_episodes_paired_by_seed(tmp_path):
    # 40 seeds: 20 both succeed, 9 only guided succeeds, 2 only the baseline, 9 both fail (baseline's failures: 4 timeouts)
    base = ["success"] * 20 + ["failure"] * 9 + ["success"] * 2 + ["timeout"] * 4 + ["failure"] * 5
    guided = ["success"] * 20 + ["success"] * 9 + ["failure"] * 2 + ["failure"] * 4 + ["timeout"] * 1 + ["failure"] * 4
    # the guided condition's episodes live in two datasets, recorded in another order: pairing goes by seed, not by index
    make_seeded(tmp_path, "frozen", "baseline", base, 100000)
    make_seeded(tmp_path, "guided-b", "qgf-beta2", guided[20:], 100020)
    make_seeded(tmp_path, "guided-a", "qgf-beta2", guided[:20], 100000)
    make_seeded(tmp_path, "other-scenes", "best-of-4", ["success"] * 5, 500000)  # no seed in common: no pairs
    report = collect_report(data_dir=tmp_path)
    comp = {c.condition: c for c in report.comparisons}
    q = comp["qgf-beta2"]
    assert (q.pairs, q.pairs_better, q.pairs_worse) == (40, 9, 2)
    assert q.mcnemar_p_one_sided == pytest.approx(hand_mcnemar_greater(9, 2), rel=1e-12) == pytest.approx(67 / 2048)
    assert q.mcnemar_p_one_sided == pytest.approx(binomtest(9, 11, 0.5, alternative="greater").pvalue, rel=1e-12)
    assert q.mcnemar_p_two_sided == pytest.approx(2 * 67 / 2048, rel=1e-12)
    assert q.mcnemar_p_one_sided < q.p_one_sided  # pairing removes the scene-to-scene variance Fisher's test carries
    assert (q.pairs_timeouts, q.pairs_baseline_timeouts) == (1, 4)
    assert comp["best-of-4"].pairs == 0 and math.isnan(comp["best-of-4"].mcnemar_p_one_sided)

    payload = json.loads(render(report, "json"))
    row = next(c for c in payload["conditions"] if c["condition"] == "qgf-beta2")
    assert (row["paired_episodes"], row["paired_better"], row["paired_worse"]) == (40, 9, 2)
    assert row["mcnemar_p_one_sided"] == pytest.approx(67 / 2048) and row["paired_timeouts"] == 1
    assert payload["paired_test"] == "mcnemar-exact"
    assert next(c for c in payload["conditions"] if c["condition"] == "best-of-4")["mcnemar_p_one_sided"] is None
    cells = _table_rows(render(report, "table"))["qgf-beta2"]
    assert cells[3] == "1/40" and cells[8] == f"{q.p_one_sided:.3g}"  # timeouts and Fisher stay where they were
    assert cells[10:13] == ["40 (+9/-2) +17.5 pp", f"{67 / 2048:.3g}", f"{2 * 67 / 2048:.3g}"]
    md = render(report, "markdown")
    assert "McNemar 1-sided" in md and "| 40 (+9/-2) +17.5 pp |" in md and "Timeouts on the 40 paired seeds: 'qgf-beta2' 1, 'baseline' 4" in md
    assert float(next(r for r in csv.DictReader(io.StringIO(render(report, "csv"))) if r["condition"] == "qgf-beta2")["mcnemar_p_two_sided"]) == row["mcnemar_p_two_sided"]
    assert "McNemar" in render(report, "latex")


def test_mcnemar_edge_cases_and_ambiguous_seeds(tmp_path):
    from qgf_core.report.stats import mcnemar_comparison

    assert mcnemar_comparison(0, 0, 12).p_two_sided == 1.0 and mcnemar_comparison(0, 0, 12).p_one_sided == 1.0
    assert math.isnan(mcnemar_comparison(0, 0, 0).p_one_sided)
    assert mcnemar_comparison(0, 5, 5).p_one_sided == pytest.approx(1.0)  # guided only ever worse: no evidence it is better
    make_seeded(tmp_path, "frozen", "baseline", ["failure"] * 4, 0)
    make_seeded(tmp_path, "g1", "qgf", ["success"] * 4, 0)
    make_seeded(tmp_path, "g2", "qgf", ["failure"] * 2, 2)  # seeds 2 and 3 twice in "qgf": ambiguous, not paired
    report = collect_report(data_dir=tmp_path)
    (comp,) = report.comparisons
    assert (comp.pairs, comp.pairs_better, comp.pairs_worse) == (2, 2, 0)
    assert any("2 seed(s) occur more than once in 'qgf'" in n for n in report.notes)


def test_paired_difference_when_a_condition_covers_part_of_the_baseline(tmp_path):
    # Baseline on 8 seeds: the first 4 (where the half-run condition also ran) fail, the last 4 succeed.
    make_seeded(tmp_path, "frozen", "baseline", ["failure"] * 4 + ["success"] * 4, 0)
    make_seeded(tmp_path, "half", "best-of-64", ["success", "success", "success", "failure"], 0)
    report = collect_report(data_dir=tmp_path)
    (comp,) = report.comparisons
    # Unpaired, 3/4 against 4/8 looks like +25 points; on the same 4 seeds it is +3 of 4 = +75 points.
    assert comp.difference == pytest.approx(0.75 - 0.5)
    assert (comp.pairs, comp.pairs_better, comp.pairs_worse) == (4, 3, 0)
    assert comp.paired_difference == pytest.approx(0.75)
    md = render(report, "markdown")
    assert "| 4 (+3/-0) +75.0 pp |" in md and "+25.0 pp" in md
    row = next(c for c in json.loads(render(report, "json"))["conditions"] if c["condition"] == "best-of-64")
    assert row["paired_difference"] == pytest.approx(0.75)
    only_baseline = collect_report(data_dir=tmp_path, datasets=["frozen"])
    assert only_baseline.comparisons == []


def test_mcnemar_pairs_sessions_written_by_the_recorder(tmp_path):
    """Sessions written by the real recording loop (simulator, dataset, session, labels): their seeds pair them."""
    from qgf_core.rollouts.dataset import RolloutWriter, rollout_features
    from qgf_core.rollouts.labels import set_label
    from qgf_core.rollouts.recorder import RecordConfig, SimEmbodiment, record_session
    from qgf_core.rollouts.session import read_session
    from qgf_core.rollouts.sources import ChunkOutput
    from qgf_core.sim.configuration_sim import ACTION_NAMES as SIM_ACTION_NAMES
    from qgf_core.sim.configuration_sim import CAMERAS as SIM_CAMERAS
    from qgf_core.sim.configuration_sim import STATE_NAMES as SIM_STATE_NAMES
    from qgf_core.sim.configuration_sim import SimConfig
    from qgf_core.sim.env import BottleToBoxEnv
    from qgf_core.sim.scene import HOME_QPOS

    class HoldStill:  # a ChunkSource: hold the home pose (no policy needed to exercise the recorder)
        def start_episode(self, seed):
            pass

        def next_chunk(self, observation, task):
            actions = np.tile(np.append(HOME_QPOS, 0.0).astype(np.float32), (50, 1))
            return ChunkOutput(actions=actions, chunk=np.zeros((50, 8), np.float32))

    import numpy as np

    features = rollout_features({cam: (16, 16) for cam in SIM_CAMERAS}, list(SIM_STATE_NAMES), list(SIM_ACTION_NAMES))
    roots = {}
    for name, condition, seed in (("frozen", "baseline", 100), ("guided", "qgf-beta2", 100), ("elsewhere", "other", 900)):
        root = tmp_path / "raw" / name
        writer = RolloutWriter(root, features, robot_type="qgf_sim")
        session = Session(condition=condition, policy={"name": "p", "fingerprint": "0" * 16}, seed=seed, timeout_s=0.4)
        write_session(root, session)
        embodiment = SimEmbodiment(BottleToBoxEnv(SimConfig(image_size=16, timeout_s=0.4)))
        record_session(embodiment, HoldStill(), writer, session, RecordConfig(episodes=3, seed=seed, timeout_s=0.4))
        embodiment.close()
        roots[name] = root
    assert [e.seed for e in read_session(roots["guided"]).episodes] == [100, 101, 102]
    for i, outcome in enumerate(["success", "success", "failure"]):  # as an operator would relabel them with `qgf label`
        set_label(roots["guided"], i, outcome, "operator")
    report = collect_report(data_dir=tmp_path)
    comp = {c.condition: c for c in report.comparisons}
    assert (comp["qgf-beta2"].pairs, comp["qgf-beta2"].pairs_better, comp["qgf-beta2"].pairs_worse) == (3, 2, 0)
    assert comp["qgf-beta2"].pairs_baseline_timeouts == 3 and comp["qgf-beta2"].mcnemar_p_one_sided == pytest.approx(0.25)
    assert comp["other"].pairs == 0


def test_paired_difference_interval_newcombe():
    """Newcombe's paired score interval: holds the estimate, mirrors when the conditions swap, stays in [-1, 1],
    does not collapse when a discordant cell is 0, and is close to Wald's where Wald is fine (many pairs)."""
    from qgf_core.report.stats import paired_difference_interval

    lo, hi = paired_difference_interval(59, 14, 2, 25)  # the tenth pass's distractor pair
    assert lo < 0.12 < hi and 0.03 < lo < 0.06 and 0.18 < hi < 0.21
    lo2, hi2 = paired_difference_interval(59, 2, 14, 25)
    assert (lo2, hi2) == pytest.approx((-hi, -lo))
    lo, hi = paired_difference_interval(237, 87, 0, 76)  # no frozen success lost: still a proper interval
    assert 0.15 < lo < 0.2175 < hi < 0.3
    lo, hi = paired_difference_interval(0, 3, 0, 0)  # every pair discordant one way
    assert -1.0 <= lo < 1.0 and hi == pytest.approx(1.0)
    lo, hi = paired_difference_interval(50, 0, 0, 50)  # concordant only: method 10 gives the point 0 (phi = 1)
    assert lo <= 0 <= hi
    b, c, n = 300, 200, 4000
    wald = 1.96 * math.sqrt((b + c - (b - c) ** 2 / n)) / n
    lo, hi = paired_difference_interval(1800, b, c, n - 1800 - b - c)
    assert lo == pytest.approx(0.025 - wald, abs=0.002) and hi == pytest.approx(0.025 + wald, abs=0.002)
    assert all(math.isnan(x) for x in paired_difference_interval(0, 0, 0, 0))
