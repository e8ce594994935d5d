"""Output that fits an 80-column terminal: every command's --help, `qgf report`, `qgf critics`, `qgf train` lines."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from qgf_cli.main import app

COMMANDS = [["record"], ["label"], ["align"], ["extract"], ["train"], ["serve"], ["export"], ["report"], ["probe"],
            ["critics"], ["demo"], ["doctor"], ["sim"], ["sim", "expert"], ["sim", "snapshot"], ["sim", "train-base"], []]


def invoke(*args: str, columns: int = 80):
    result = CliRunner().invoke(app, list(args), env={"COLUMNS": str(columns), "NO_COLOR": "1", "TERM": "dumb"})
    return result


@pytest.mark.parametrize("command", COMMANDS, ids=lambda c: " ".join(c) or "qgf")
def test_help_reads_at_80_columns(command):
    result = invoke(*command, "--help")
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert all(len(line) <= 80 for line in lines), "\n".join(line for line in lines if len(line) > 80)
    assert "<bool>" not in result.output, "a flag is shown as taking a value"
    assert "…" not in result.output, "help text or a default was cut"
    for line in lines:
        inner = line.strip("│ ").rstrip()
        if line.startswith("│ ") and inner.startswith("-") and "  " in inner:
            names = inner.split("  ", 1)[0]
            assert len(names) <= 34, f"option names take {len(names)} columns, leaving the description too little: {line}"


def test_flags_are_shown_as_flags_and_export_replan_default_is_the_policys():
    out = invoke("export", "--help").output
    assert "--no-critic  " in out or "--no-critic\n" in out
    row = next(i for i, line in enumerate(out.splitlines()) if "--replan-every" in line)
    block = " ".join(out.splitlines()[row:row + 3])
    assert "default: the SmolVLA's" in block and "[default: 0]" not in block


def test_report_compact_fits_80_columns_and_wide_has_every_column(tmp_path):
    from test_report import make_seeded

    make_seeded(tmp_path, "frozen", "baseline", ["success"] * 5 + ["timeout"] * 3 + ["failure"] * 2, 100)
    make_seeded(tmp_path, "guided", "qgf-beta2-best-of-64", ["success"] * 8 + ["failure"] * 2, 100)
    make_seeded(tmp_path, "other", "best-of-4", ["success"] * 3, 900)  # no seed in common with the baseline
    compact = invoke("report", "--data-dir", str(tmp_path))
    assert compact.exit_code == 0, compact.output
    lines = compact.output.splitlines()
    assert all(len(line) <= 80 for line in lines), compact.output
    header = next(line for line in lines if line.startswith("Condition"))
    assert header.split() == ["Condition", "Success", "95%", "CI", "Timeouts", "Paired", "McNemar", "p"]
    guided = next(line for line in lines if line.startswith("qgf-beta2-best-of-64"))
    assert guided.split()[1:6] == ["8/10", "80.0%", "49.0-94.3", "0", "+30.0"]
    other = next(line for line in lines if line.startswith("best-of-4"))
    assert other.split()[1:] == ["3/3", "100.0%", "43.9-100.0", "0"]  # nothing paired: blank, never nan
    assert "nan" not in compact.output.lower() and "on 10 seeds paired with 'baseline': +3/-0" in " ".join(lines)

    wide = invoke("report", "--data-dir", str(tmp_path), "--wide")
    assert wide.exit_code == 0 and "McNemar 2-sided" in wide.output and "p one-sided" in wide.output
    assert all("…" not in line for line in wide.output.splitlines())


def test_train_prints_only_what_the_target_uses_and_quality_as_a_short_table(tmp_path):
    import torch
    from chunk_store_factory import make_chunk_store

    torch.set_num_threads(1)
    store = make_chunk_store(tmp_path / "chunks.h5", episodes=6, token_shape=(8, 16))
    result = invoke("train", str(store), "--data-dir", str(tmp_path), "--device", "cpu", "--name", "mc", "--steps", "4",
                    "--eval-every", "2", "--dim-model", "16", "--batch-size", "8")  # the sim preset: Monte-Carlo target
    assert result.exit_code == 0, result.output
    out = result.output
    rounds = [line for line in out.splitlines() if line.startswith("round ") and "(step" in line]
    assert rounds and all("L_Q " in r and "val return " in r for r in rounds), out
    assert "L_V" not in out and "val TD" not in out and "nan" not in out.lower(), out
    assert "Critic quality on " in out and "AUROC of Q for eventual success" in out
    assert "same_obs_rank_accuracy (no observation with several chunks" in " ".join(out.split())
    assert all(len(line) <= 80 for line in out.splitlines()), out
