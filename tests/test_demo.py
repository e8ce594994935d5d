"""`qgf demo` end to end, reduced: every lifecycle step runs as a real `qgf` process on the simulator."""

from __future__ import annotations

import json
import subprocess
import sys


def test_reduced_demo_runs_every_step_and_reports(tiny_policy_dir, tmp_path):
    root = tmp_path / "demo"
    result = subprocess.run(
        [sys.executable, "-m", "qgf_cli", "demo", "--data-dir", str(root), "--policy", str(tiny_policy_dir),
         "--critic-episodes", "2", "--eval-episodes", "1", "--epochs", "1", "--timeout-s", "2",
         "--critic-dim-model", "32", "--critic-layers", "1"],
        capture_output=True, text=True, timeout=900,
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    # it teaches the real sequence: each step's command is printed before it runs
    for step in ("qgf record", "qgf align", "qgf extract", "qgf train", "qgf report"):
        assert step in result.stdout, f"demo did not print `{step}`"
    # and leaves every artifact under the data directory it names
    assert (root / "chunks.h5").exists()
    critic = root / "critics" / "demo-critic"
    config = json.loads((critic / "config.json").read_text())
    assert config["policy"]["fingerprint"]
    for name in ("critic-rollouts", "eval-baseline", "eval-qgf-beta2"):
        session = json.loads((root / "raw" / name / "qgf_session.json").read_text())
        assert len(session["episodes"]) == (2 if name == "critic-rollouts" else 1)
    guided = json.loads((root / "raw" / "eval-qgf-beta2" / "qgf_session.json").read_text())
    assert guided["critic"] is not None and guided["beta"] == 2.0
    assert "baseline" in result.stdout and "qgf-beta2" in result.stdout  # the report's conditions
