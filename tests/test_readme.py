"""Every shell line of README.md, so the README cannot drift from the commands.

The README's ```bash blocks are read line by line (a trailing backslash continues a line, `# ...` after a
command is a comment). Two tests:

- `test_every_readme_line_is_covered_and_its_qgf_commands_parse` (fast, default): every line is either run
  by the slow test or listed in SKIPPED with the reason, and every `qgf ...` in it parses (options, types,
  sub-commands) with the real typer app, without running it.
- `test_readme_lines_run_on_a_fresh_data_dir` (slow, `pytest -m slow tests/test_readme.py`, ~20-30 min on 2
  cores): runs every line for real, in order, in an empty working directory (so `data/` is a fresh data
  directory, `docs` and `outputs` are written there), with the counts made small by SUBSTITUTIONS below.
  Servers (`qgf serve`) run in the background until they listen; the stock robot client runs until the
  server has served it a whole chunk.
"""

from __future__ import annotations

import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
BIN = Path(sys.executable).parent

# Lines not run, and why (matched against the line as written in the README).
SKIPPED = {
    "./install.sh && .venv/bin/qgf demo": "install.sh installs system packages and syncs .venv, the environment this test runs in; "
                                          "`qgf demo` is tests/test_demo.py's",
    "./install.sh && .venv/bin/pytest": "install.sh as above; `pytest` is this suite itself",
    "hf download USER/qgf-guided --local-dir policies/guided": "the hub is unreachable here (a copy stands in for it in tests/test_hub_ready.py)",
    "qgf push data/critics/c1 USER/qgf-critic": "the hub is unreachable here; `qgf push --to-dir` (the next lines) writes the same files locally",
    "qgf push data/policies/guided-hub USER/qgf-guided": "the hub is unreachable here; tests/test_hub_ready.py pushes an export with --to-dir "
                                                        "and serves and loads it back",
}

# (pattern, replacement, why), applied in order to every line before it runs. `{tmp}` is the working
# directory, `{port}` a free port, `{repo}` this checkout.
SUBSTITUTIONS = [
    (r"--episodes 40\b", "--episodes 2 --timeout-s 20", "2 episodes (align keeps one for validation) of at most 20 s on the clock, not 40 of up to 180 s"),
    (r"--episodes 320 --scene-repeats 8 --workers 2", "--episodes 16 --scene-repeats 4 --workers 2 --timeout-s 13",
     "four scenes of four draws on a 13 s clock: two of them then end both ways, which --contrast-weight needs"),
    (r"--val-episodes 39", "--val-episodes 1", "all but one of the 2 held-out episodes"),
    (r"--episodes 800 --seed 400000 --scene-repeats 4 --timeout-s 30", "--episodes 16 --seed 400000 --scene-repeats 4 --timeout-s 13",
     "the loop's round: four scenes of four draws on a 13 s clock, frozen and guided"),
    (r"--steps 600 ", "--steps 4 --eval-every 2 ", "4 optimizer steps"),
    (r"--episodes 100 --seed 500000", "--episodes 1 --seed 500000 --timeout-s 20", "one screen episode of at most 20 s"),
    (r"sim expert --episodes 20", "sim expert --episodes 1", "one scripted episode"),
    (r"sim train-base --episodes 15 --steps 3000 --ship", "sim train-base --episodes 1 --steps 2 --out {tmp}/base_policy",
     "one demonstration, two steps, and never --ship: that would replace the package's shipped policy"),
    (r"--states 20", "--states 1 --chunks 2 --rollouts 1 --timeout-s 20", "one state, two chunks, one short rollout each"),
    (r"--steps 6000", "--steps 4 --eval-every 2", "4 optimizer steps"),
    (r"^(qgf train(?!.*--steps)(?!.*--preset paper).*)$", r"\1 --steps 4 --eval-every 2", "4 optimizer steps instead of the preset's 3000"),
    (r"^(qgf train --preset paper.*)$", r"\1 --epochs 1", "1 epoch instead of the paper's 20"),
    (r"--env.type=qgf_bottle_box", "--env.type=qgf_bottle_box --env.timeout_s=20", "episodes of at most 20 s"),
    (r"--eval.n_episodes=10", "--eval.n_episodes=1", "one evaluation episode"),
    (r"--output_dir=/tmp/eval_base", "--output_dir={tmp}/outputs/eval/base", "inside the working directory"),
    (r"cd qgf_core/assets/base_policy", "cd {repo}/qgf_core/assets/base_policy", "the checkout's shipped policy (the working directory is elsewhere)"),
    (r"--dataset.num_episodes=5", "--dataset.num_episodes=1", "one episode"),
    (r"--dataset.episode_time_s=60", "--dataset.episode_time_s=15", "15 s"),
    (r"127\.0\.0\.1:8080", "127.0.0.1:{port}", "a free port (other servers may be running on this machine)"),
    (r"qgf_core/assets/critic --to-dir /tmp/qgf-critic", "{repo}/qgf_core/assets/critic --to-dir {tmp}/qgf-critic",
     "the checkout's shipped critic, pushed into the working directory"),
    (r"--port 8081 ", "", "the next substitution gives every server a free port"),
    (r"^qgf serve ", "qgf serve --port {port} ", "a free port"),
]


def readme_lines(text: str | None = None) -> list[str]:
    """The README's shell lines, continuations joined, comments and blank lines dropped."""
    text = README.read_text() if text is None else text
    lines: list[str] = []
    for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S):
        pending = ""
        for raw in block.splitlines():
            line = pending + raw.strip()
            if line.endswith("\\"):
                pending = line[:-1].rstrip() + " "
                continue
            pending = ""
            line = re.sub(r"\s+#\s.*$", "", line).strip() if not line.startswith("#") else ""
            if line:
                lines.append(line)
    return lines


def substitute(line: str, **values) -> str:
    for pattern, replacement, _why in SUBSTITUTIONS:
        line = re.sub(pattern, replacement, line)
    return line.format(**values) if values else line


def qgf_invocations(line: str) -> list[list[str]]:
    """The argument lists of the `qgf ...` commands in one line (`a && b`, `(cd X && c)`, `c &`)."""
    out = []
    for part in re.split(r"&&|;|\|", line.strip().strip("()").rstrip("&")):
        words = shlex.split(part)
        if words and Path(words[0]).name == "qgf":
            out.append(words[1:])
    return out


def test_every_readme_line_is_covered_and_its_qgf_commands_parse():
    from typer.main import get_command

    try:  # typer >= 0.29 carries its own copy of click
        from typer._click.core import Context
        from typer._click.exceptions import UsageError
    except ImportError:  # pragma: no cover
        from click import Context, UsageError

    from qgf_cli.main import app

    lines = readme_lines()
    assert len(lines) > 30, "the README's command blocks were not found"
    assert set(SKIPPED) <= set(lines), f"SKIPPED names lines the README no longer has: {set(SKIPPED) - set(lines)}"
    group = get_command(app)
    for line in lines:
        if line in SKIPPED:
            continue
        for args in qgf_invocations(substitute(line, tmp="/tmp/x", port=1, repo=str(REPO))):
            args = [a if a != "data/raw/<name>" else "data/raw/session" for a in args]
            command, ctx = group, Context(group, info_name="qgf")
            try:
                while hasattr(command, "resolve_command"):  # a group: qgf -> sim -> expert
                    name, command, args = command.resolve_command(ctx, args)
                    ctx = Context(command, info_name=name, parent=ctx)
                command.parse_args(ctx, list(args))
            except UsageError as exc:
                pytest.fail(f"README line does not parse: {line!r}: {exc.format_message()}")


# --------------------------------------------------------------------------- running them


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Background:
    """A line run in the background, its output collected."""

    def __init__(self, line: str, cwd: Path, env: dict):
        self.line, self.output = line, []
        self.proc = subprocess.Popen(["bash", "-c", f"exec {line}"], cwd=cwd, env=env, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, start_new_session=True)
        threading.Thread(target=lambda: [self.output.append(text) for text in self.proc.stdout], daemon=True).start()

    def text(self) -> str:
        return "".join(self.output)

    def wait_for(self, pattern: str, timeout: float) -> bool:
        deadline = time.time() + timeout
        while time.time() < deadline and self.proc.poll() is None:
            if re.search(pattern, self.text()):
                return True
            time.sleep(1)
        return bool(re.search(pattern, self.text()))

    def stop(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)


def _served_a_whole_chunk(cwd: Path) -> bool:
    import json

    for log in (cwd / "data" / "serve").glob("*.jsonl"):
        for row in log.read_text().splitlines():
            try:
                if json.loads(row).get("timestep", -1) >= 49:
                    return True
            except ValueError:
                continue
    return False


@pytest.mark.slow
def test_readme_lines_run_on_a_fresh_data_dir(tmp_path):
    env = {**os.environ, "PATH": f"{BIN}:/usr/bin:/bin", "HF_HUB_OFFLINE": "1", "COLUMNS": "100"}
    env.pop("QGF_DATA_DIR", None)
    port = _free_port()
    servers: list[Background] = []
    ran, lines = [], readme_lines()
    try:
        for line in lines:
            if line in SKIPPED:
                continue
            command = substitute(line, tmp=tmp_path, port=port, repo=REPO)
            if "<name>" in command:  # the session the `qgf record` above wrote
                newest = max((tmp_path / "data" / "raw").iterdir(), key=lambda p: p.stat().st_mtime)
                command = command.replace("<name>", newest.name)
            if command.startswith("qgf serve"):
                server = Background(command.rstrip("& "), tmp_path, env)
                servers.append(server)
                assert server.wait_for(r"Listening on", 600), f"{line!r} did not start listening:\n{server.text()[-3000:]}"
                if not command.endswith("&"):  # the README runs it in the foreground: stop it once it listens
                    server.stop()
                    servers.remove(server)
                ran.append(line)
                continue
            if "robot_client" in command:  # runs until stopped: until the server has served it a whole chunk
                client = Background(command, tmp_path, env)
                deadline = time.time() + 600
                while time.time() < deadline and client.proc.poll() is None and not _served_a_whole_chunk(tmp_path):
                    time.sleep(2)
                client.stop()
                assert _served_a_whole_chunk(tmp_path), f"{line!r}:\n{client.text()[-3000:]}"
                for server in servers:
                    server.stop()
                servers.clear()
                ran.append(line)
                continue
            result = subprocess.run(["bash", "-c", command], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=1800)
            assert result.returncode == 0, f"README line failed: {line!r}\nran: {command}\n{(result.stdout + result.stderr)[-4000:]}"
            ran.append(line)
    finally:
        for server in servers:
            server.stop()
    assert len(ran) == len(lines) - len(SKIPPED)
