"""The CLI surface: fast help, version, commands listed, known errors as one line with exit code 2."""

from __future__ import annotations

import subprocess
import sys

import pytest

QGF = [sys.executable, "-m", "qgf_cli"]
# Every command the README and docs/architecture.md name, in the README's order.
COMMANDS = ["record", "label", "align", "extract", "train", "serve", "export", "push", "report", "pair", "probe", "critics", "demo", "doctor", "sim"]


def run(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([*QGF, *args], capture_output=True, text=True, timeout=120, **kw)


def test_help_lists_every_command_and_no_other():
    from qgf_cli.main import COMMANDS as REGISTERED

    assert [name for name, _, _ in REGISTERED] == COMMANDS, "a command was added or removed: update COMMANDS here and the docs"
    result = run("--help")
    assert result.returncode == 0, result.stderr
    for name in COMMANDS:
        assert f" {name} " in result.stdout, f"`qgf --help` does not list {name}"


def test_version():
    from qgf_core import __version__

    result = run("--version")
    assert result.returncode == 0
    assert result.stdout.strip() == f"qgf {__version__}"


def test_help_does_not_import_torch_or_lerobot():
    result = subprocess.run([sys.executable, "-X", "importtime", "-m", "qgf_cli", "--help"], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0
    imported = {line.rsplit("|", 1)[-1].strip() for line in result.stderr.splitlines() if "|" in line}
    heavy = sorted(imported & {"torch", "lerobot", "mujoco", "h5py", "transformers", "scipy", "matplotlib"})
    assert heavy == [], f"`qgf --help` imports {heavy}; keep heavy imports inside the commands"


@pytest.mark.parametrize("command", [c for c in COMMANDS if c != "sim"])
def test_each_command_help_has_an_example(command):
    result = run(command, "--help")
    assert result.returncode == 0, result.stderr
    assert "Example" in result.stdout, f"`qgf {command} --help` shows no example"


def test_known_error_is_one_line_and_exit_code_2(tmp_path):
    result = run("label", str(tmp_path / "no-such-dataset"), "--list")
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    lines = [line for line in result.stderr.strip().splitlines() if line.strip()]
    assert lines and "Error:" in lines[0] and "no-such-dataset" in result.stderr
