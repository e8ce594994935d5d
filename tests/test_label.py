"""`qgf label`: the episode table, setting outcomes by hand (with history), and one-line errors."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from recording_factory import make_recording
from typer.testing import CliRunner


def qgf(*args, **kw):
    from qgf_cli.main import app

    return CliRunner().invoke(app, [str(a) for a in args], catch_exceptions=True, **kw)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    return make_recording(tmp_path_factory.mktemp("label") / "s1", [(30, "success"), (20, "failure"), (16, None)],
                          policy={"name": "p", "path": "p", "fingerprint": "f"})


@pytest.fixture
def dataset(recorded, tmp_path):
    """A fresh copy of the three-episode recording for each test (episode 2 is unlabelled)."""
    return Path(shutil.copytree(recorded, tmp_path / "raw" / "s1"))


def test_list_shows_every_episode_with_outcome_and_source(dataset):
    result = qgf("label", dataset, "--list")
    assert result.exit_code == 1, result.output  # episode 2 has no label: the check says "Inconsistent" (issue 29 item 5)
    lines = [line for line in result.output.splitlines() if line.startswith("│")]
    assert len(lines) == 3
    assert "success" in lines[0] and "simulator" in lines[0] and "30" in lines[0]
    assert "failure" in lines[1]
    assert "-" in lines[2] and "simulator" not in lines[2]  # not labelled yet


def test_operator_label_overrides_and_keeps_history(dataset):
    from qgf_core.rollouts.labels import read_labels

    frames_before = sorted((p, p.stat().st_mtime_ns) for p in (dataset / "data").rglob("*.parquet"))
    result = qgf("label", dataset, "--episode", "0", "--outcome", "failure")
    assert result.exit_code == 0, result.output
    result = qgf("label", dataset, "--episode", "2", "--outcome", "t")
    assert result.exit_code == 0, result.output
    labels = read_labels(dataset)
    assert (labels[0].outcome, labels[0].source) == ("failure", "operator")
    assert [(h["outcome"], h["source"]) for h in labels[0].history] == [("success", "simulator")]
    assert (labels[2].outcome, labels[2].history) == ("timeout", [])
    assert (labels[1].outcome, labels[1].source) == ("failure", "simulator")
    # Re-running label keeps everything, and the recorded frames were never rewritten.
    result = qgf("label", dataset, "--episode", "0", "--outcome", "success")
    assert [h["outcome"] for h in read_labels(dataset)[0].history] == ["success", "failure"]
    assert sorted((p, p.stat().st_mtime_ns) for p in (dataset / "data").rglob("*.parquet")) == frames_before
    listed = qgf("label", dataset, "--list").output
    assert "operator" in listed


def test_interactive_labelling(dataset):
    from qgf_core.rollouts.labels import read_labels

    # Episode 2 -> failure; a typo (episode 9) is reported and the session goes on; empty line ends.
    result = qgf("label", dataset, input="2\nf\n9\ns\n\n")
    assert result.exit_code == 0, result.output
    assert "does not exist" in result.output
    labels = read_labels(dataset)
    assert (labels[2].outcome, labels[2].source) == ("failure", "operator")
    assert 9 not in labels


@pytest.mark.parametrize(
    "args, words",
    [
        (["--episode", "3", "--outcome", "success"], ["Episode 3", "0-2"]),
        (["--episode", "0", "--outcome", "maybe"], ["maybe", "success, failure, timeout"]),
        (["--episode", "0"], ["--outcome"]),
    ],
)
def test_bad_label_input_is_one_clear_error(dataset, args, words):
    from qgf_core.errors import QGFError
    from qgf_core.rollouts.labels import read_labels

    before = read_labels(dataset)
    result = qgf("label", dataset, *args)
    assert isinstance(result.exception, QGFError), result.output
    assert all(w in str(result.exception) for w in words), str(result.exception)
    assert read_labels(dataset) == before


def test_missing_or_foreign_dataset_exits_2_with_one_line(tmp_path):
    for path in (tmp_path / "nope", tmp_path):  # missing; a directory that is no LeRobotDataset
        result = subprocess.run([sys.executable, "-m", "qgf_cli", "label", str(path), "--list"],
                                capture_output=True, text=True, timeout=120)
        assert result.returncode == 2
        lines = [line for line in result.stderr.splitlines() if line.strip()]
        assert "Traceback" not in result.stderr and lines[0].startswith("Error:") and str(path.name) in result.stderr


@pytest.mark.parametrize(
    "file, text, words",
    [
        ("qgf_session.json", "{torn", ["qgf_session.json", "not valid JSON"]),
        ("qgf_session.json", '{"format": "qgf-session", "version": 7}', ["version 7", "upgrade qgf"]),
        ("qgf_session.json", '{"format": "qgf-session", "version": 1, "condition": "c", "policy": {}, "colour": 1}',
         ["fields of a qgf session", "colour"]),
        ("qgf_labels.json", "[1, 2]", ["qgf_labels.json", "JSON object"]),
        ("qgf_labels.json", '{"format": "qgf-labels", "version": 1, "episodes": {"0": {"outcome": "success"}}}',
         ["does not hold qgf labels"]),
    ],
)
def test_damaged_session_or_labels_file_is_one_sentence_and_left_alone(dataset, file, text, words):
    """Every way these small JSON files can be damaged ends in one QGFError naming the file; nothing is rewritten."""
    from qgf_core.errors import QGFError
    from qgf_core.rollouts.labels import read_labels
    from qgf_core.rollouts.session import read_session

    (dataset / file).write_text(text)
    with pytest.raises(QGFError) as caught:
        (read_session if file == "qgf_session.json" else read_labels)(dataset)
    message = str(caught.value)
    assert all(w in message for w in words), message
    assert "\n" not in message and (dataset / file).read_text() == text
    if file == "qgf_labels.json":  # and the command says the same sentence
        result = qgf("label", dataset, "--list")
        assert isinstance(result.exception, QGFError) and str(result.exception) == message
