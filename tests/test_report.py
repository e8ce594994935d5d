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
                         "--plot", str(tmp_path / "r.png")], capture_output=True, text=True, cwd=REPO, env=env, timeout=60)
    assert ok.returncode == 0, ok.stderr
    payload = json.loads(ok.stdout)
    assert [c["successes"] for c in payload["conditions"]] == [19, 34] and (tmp_path / "r.png").exists()
    bad = subprocess.run([sys.executable, "-m", "qgf_cli.main", "report", "--data-dir", str(tmp_path), "--episodes", "9-3"],
                         capture_output=True, text=True, cwd=REPO, env=env, timeout=60)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr and "runs backwards" in bad.stderr
