"""One sentence instead of a traceback: a corrupt chunk store under `qgf train`, and Ctrl-C in any command.

Real pieces: a chunk store written with h5py (chunk_store_factory) and then damaged on disk, the real
`qgf` process interrupted with SIGINT.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}


def _damaged_store(tmp_path: Path) -> Path:
    """A chunk store whose header opens but whose token B-tree is overwritten (what a bad disk block does)."""
    from chunk_store_factory import make_chunk_store

    path = make_chunk_store(tmp_path / "chunks.h5", episodes=6)
    data = bytearray(path.read_bytes())
    data[len(data) - 20000 : len(data) - 10000] = bytes(10000)
    path.write_bytes(bytes(data))
    return path


def test_a_read_error_deep_in_h5py_is_one_sentence_naming_the_file(tmp_path):
    from qgf_cli.errors import friendly_message
    from qgf_core.chunks.store import open_store

    path = _damaged_store(tmp_path)
    with open_store(path) as store:  # the header is intact: the damage shows only when the tokens are read
        with pytest.raises(OSError) as err:
            store.tokens(np.arange(store.num_frames))
    assert "HDF5" not in str(err.value)  # h5py's plain OSError: the old check missed it and train showed a traceback
    message = friendly_message(err.value)
    assert message is not None and message.startswith(f"Could not read the HDF5 file {path} (")
    assert "corrupt or truncated" in message and "\n" not in message
    assert friendly_message(OSError("Disk quota exceeded")) is None  # other OSErrors are not blamed on HDF5


@pytest.mark.slow
def test_train_on_a_damaged_store_is_one_sentence(tmp_path):
    path = _damaged_store(tmp_path)
    out = subprocess.run([sys.executable, "-m", "qgf_cli.main", "train", str(path), "--data-dir", str(tmp_path / "data"), "--name", "c1",
                          "--epochs", "1", "--dim-model", "16", "--layers", "1", "--heads", "2"],
                         capture_output=True, text=True, cwd=tmp_path, env=ENV, timeout=900)
    assert out.returncode == 2 and "Traceback" not in out.stderr + out.stdout, out.stderr[-3000:]
    assert f"Could not read the HDF5 file {path}" in out.stderr + out.stdout


@pytest.mark.slow
def test_ctrl_c_says_what_was_kept_and_exits_130(tmp_path):
    from chunk_store_factory import make_chunk_store

    path = make_chunk_store(tmp_path / "chunks.h5", episodes=6)
    cmd = [sys.executable, "-m", "qgf_cli.main", "train", str(path), "--data-dir", str(tmp_path / "data"), "--name", "c1",
           "--epochs", "100000", "--dim-model", "16", "--layers", "1", "--heads", "2"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    seen = ""
    try:
        deadline = time.monotonic() + 900
        while "L_Q" not in seen and time.monotonic() < deadline:  # training is under way (a step or epoch line)
            line = proc.stdout.readline()
            if not line:
                break
            seen += line
        assert "L_Q" in seen, seen[-3000:]
        proc.send_signal(signal.SIGINT)
        rest, _ = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, rest[-3000:]
    assert "Interrupted; finished work kept: " in rest and "Traceback" not in rest
