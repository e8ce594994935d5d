"""The layering in pyproject.toml ([tool.importlinter]) is checked, not hoped for: `lint-imports` runs here."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
LINT_IMPORTS = Path(sys.executable).parent / "lint-imports"  # installed by the `test` extra into .venv/bin

# Imports that run up the layers today, each being removed by issue 15's sampling-path work (the lead's
# files). The test fails on any import not listed here; delete a line when its import is gone.
KNOWN_VIOLATIONS: set[str] = set()  # none left: the recorder gets its remote source from the CLI, names live in sim


def _lint(cwd: Path) -> tuple[int, set[str], str]:
    if not LINT_IMPORTS.exists():
        pytest.fail(f"{LINT_IMPORTS} is missing; install the test extra (uv sync --extra test).")
    result = subprocess.run([str(LINT_IMPORTS), "--no-cache"], cwd=cwd, capture_output=True, text=True, timeout=120)
    out = result.stdout + result.stderr
    return result.returncode, set(re.findall(r"^- (\S+ -> \S+)", out, flags=re.M)), out


def test_the_code_keeps_the_layers():
    code, broken, out = _lint(ROOT)
    if code == 0:
        return
    assert broken, f"lint-imports failed without naming a broken import:\n{out[-3000:]}"
    new = broken - KNOWN_VIOLATIONS
    assert not new, f"imports that run up the layers (see [tool.importlinter] in pyproject.toml): {sorted(new)}"
    pytest.xfail(f"known layer violations still present: {sorted(broken)}")


@pytest.mark.parametrize(
    "module, line, expected",
    [
        ("qgf_core/errors.py", "import qgf_cli.main", "qgf_core.errors -> qgf_cli.main"),
        ("qgf_core/chunks/store.py", "import qgf_core.serve.server", "qgf_core.chunks.store -> qgf_core.serve.server"),
        ("qgf_core/policy/tiny.py", "import qgf_core.critic.modeling_critic", "qgf_core.policy.tiny -> qgf_core.critic.modeling_critic"),
    ],
)
def test_the_contract_catches_an_import_up_the_layers(tmp_path, module, line, expected):
    """A copy of the packages with one import added against the layers: lint-imports names that import."""
    ignore = shutil.ignore_patterns("assets", "__pycache__")
    for package in ("qgf_cli", "qgf_core"):
        shutil.copytree(ROOT / package, tmp_path / package, ignore=ignore)
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    target = tmp_path / module
    target.write_text(target.read_text() + f"\n{line}\n")
    code, broken, out = _lint(tmp_path)
    assert code != 0 and expected in broken, out[-3000:]
