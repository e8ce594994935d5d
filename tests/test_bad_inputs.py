"""Every bad input of issue 29 item 4 is one sentence and exit 2, never a traceback, from a real `qgf` process.

Each row runs `python -m qgf_cli.main ...` (the installed entry point's code) in a fresh process. Rows
that fail before any model loads (the clock, a truncated critic, a directory or device as --out) must
fail at the door, so the table stays fast. A read-only data directory is a read-only bind mount in a
private mount namespace when the test runs as root (root writes through permission bits), else a
`chmod a-w` copy. The table, with the sentence each row printed, is written to bad_inputs.txt in
the test's tmp dir.
"""

from __future__ import annotations

import os
import re
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO), "COLUMNS": "400"}


def _can_mount_read_only(folder: Path) -> bool:
    if shutil.which("unshare") is None:
        return False
    probe = subprocess.run(["unshare", "--mount", "sh", "-c", 'mount --bind -o ro "$0" "$0" && ! touch "$0/probe" 2>/dev/null', str(folder)],
                           capture_output=True)
    return probe.returncode == 0 and not (folder / "probe").exists()


@pytest.fixture(scope="module")
def workspace(tmp_path_factory, tiny_policy_dir):
    from recording_factory import make_recording

    from qgf_core.paths import shipped_critic_dir
    from qgf_core.policy.loading import policy_identity

    base = tmp_path_factory.mktemp("bad_inputs")
    ro = base / "ro"  # a data directory with one finished recording, made read-only per row
    make_recording(ro / "raw" / "s1", [(30, "success"), (20, "failure")], policy=policy_identity(tiny_policy_dir))
    truncated = base / "truncated" / "critics" / "c1"  # `--critic latest` finds it: a finished critic, weights cut short
    truncated.mkdir(parents=True)
    shutil.copy(shipped_critic_dir() / "config.json", truncated / "config.json")
    weights = (shipped_critic_dir() / "model.safetensors").read_bytes()
    (truncated / "model.safetensors").write_bytes(weights[: len(weights) // 2])
    (base / "a_directory").mkdir()
    device = base / "full"
    try:  # the node /dev/full is (char 1, 7), made here so that a regression cannot replace the real one
        os.mknod(device, 0o666 | stat.S_IFCHR, os.makedev(1, 7))
    except OSError:
        os.mkfifo(device)
    if os.geteuid() == 0:
        wrap = _can_mount_read_only(ro)
    else:
        for p in sorted(ro.rglob("*"), reverse=True) + [ro]:
            p.chmod(p.stat().st_mode & ~0o222)
        wrap = False
    return {"base": base, "ro": ro, "wrap": wrap, "policy": tiny_policy_dir, "device": device}


# (row, argv after `qgf`, read-only data dir?, stdout to /dev/full?, the sentence (regex, whole line after "Error: "))
CASES = [
    ("record --timeout-s nan", ["record", "--timeout-s", "nan", "--data-dir", "{base}/d1"], False, False,
     r"--timeout-s must be a finite number of seconds, at least one control step \(1/15 s\); got nan\."),
    ("record --timeout-s inf", ["record", "--timeout-s", "inf", "--data-dir", "{base}/d1"], False, False,
     r"--timeout-s must be a finite number of seconds, at least one control step \(1/15 s\); got inf\."),
    ("record --timeout-s 1e-9", ["record", "--timeout-s", "1e-9", "--data-dir", "{base}/d1"], False, False,
     r"--timeout-s must be a finite number of seconds, at least one control step \(1/15 s\); got 1e-09\."),
    ("record in a read-only data dir", ["record", "--episodes", "1", "--data-dir", "{ro}", "--name", "new"], True, False,
     r"Cannot record into {ro}/raw/new: {ro}/raw is (on a read-only file system|not writable by this user); pass a --data-dir / --out on a writable disk\."),
    ("record --resume in a read-only data dir", ["record", "--episodes", "1", "--data-dir", "{ro}", "--name", "s1", "--resume"], True, False,
     r"Cannot record into {ro}/raw/s1: {ro}/raw/s1 is (on a read-only file system|not writable by this user); pass a --data-dir / --out on a writable disk\."),
    ("label in a read-only data dir", ["label", "{ro}/raw/s1", "--episode", "0", "--outcome", "failure"], True, False,
     r"Cannot label {ro}/raw/s1: {ro}/raw/s1 is (on a read-only file system|not writable by this user); labels are written beside the data, so copy the dataset to a writable disk\."),
    ("align in a read-only data dir", ["align", "{ro}/raw", "--data-dir", "{ro}", "--policy", "{policy}", "--val-episodes", "0"], True, False,
     r"Cannot create a file in {ro} to write chunks\.h5 \((read-only file system|permission denied)\); make that folder writable or pick another path\."),
    ("align --out an existing directory", ["align", "{ro}/raw", "--out", "{base}/a_directory", "--policy", "{policy}"], False, False,
     r"Refusing to write {base}/a_directory: it is a directory, and qgf only replaces regular files; name a file path instead\."),
    ("align --out a device node (as /dev/full)", ["align", "{ro}/raw", "--out", "{device}", "--policy", "{policy}"], False, False,
     r"Refusing to write {device}: it is a (character device|named pipe), and qgf only replaces regular files; name a file path instead\."),
    ("record --critic latest, truncated model.safetensors", ["record", "--critic", "latest", "--data-dir", "{base}/truncated"], False, False,
     r"{base}/truncated/critics/c1/model\.safetensors is not a readable safetensors file \(.*\): it is truncated or corrupt; re-run `qgf train` for it or pass another --critic\."),
    ("serve --critic latest, truncated model.safetensors", ["serve", "--critic", "latest", "--data-dir", "{base}/truncated", "--port", "0"], False, False,
     r"{base}/truncated/critics/c1/model\.safetensors is not a readable safetensors file \(.*\): it is truncated or corrupt; re-run `qgf train` for it or pass another --critic\."),
    ("qgf report > /dev/full", ["report", "--data-dir", "{ro}"], False, True,
     r"Could not write the output to standard output \(No space left on device\); send it to a file on a disk with space or to a program that reads it\."),
]


@pytest.mark.parametrize("row, argv, read_only, to_full, sentence", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_one_sentence_and_exit_2(workspace, row, argv, read_only, to_full, sentence):
    fill = {k: str(v) for k, v in workspace.items() if isinstance(v, Path)}
    cmd = [sys.executable, "-m", "qgf_cli.main", *(a.format(**fill) for a in argv)]
    if read_only and os.geteuid() == 0:
        if not workspace["wrap"]:
            pytest.skip("running as root without mount namespaces: no way to make the data directory read-only")
        cmd = ["unshare", "--mount", "sh", "-c", 'mount --bind -o ro "$0" "$0" && exec "$@"', fill["ro"], *cmd]
    before = sorted(str(p) for p in workspace["ro"].rglob("*"))
    stdout = open("/dev/full", "w") if to_full else subprocess.PIPE  # noqa: SIM115 - closed below
    try:
        out = subprocess.run(cmd, stdout=stdout, stderr=subprocess.PIPE, text=True, cwd=workspace["base"], env=ENV, timeout=300)
    finally:
        if to_full:
            stdout.close()
    text = (out.stdout or "") + out.stderr
    assert out.returncode == 2 and "Traceback" not in text and "Exception ignored" not in text, (row, out.returncode, text[-3000:])
    errors = [line for line in out.stderr.splitlines() if line.startswith("Error: ")]
    assert len(errors) == 1, (row, out.stderr[-2000:])
    pattern = sentence.format(**{k: re.escape(v) for k, v in fill.items()})
    assert re.fullmatch(pattern, errors[0].removeprefix("Error: ")), (row, errors[0])
    assert sorted(str(p) for p in workspace["ro"].rglob("*")) == before  # nothing written or removed
    assert stat.S_ISCHR(os.lstat(workspace["device"]).st_mode) or stat.S_ISFIFO(os.lstat(workspace["device"]).st_mode)
    with open(workspace["base"] / "bad_inputs.txt", "a") as table:
        table.write(f"{row} | exit {out.returncode} | {errors[0].removeprefix('Error: ')}\n")
