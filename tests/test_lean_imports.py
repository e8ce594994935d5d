"""Start-up: the policy layer imports SmolVLA's lerobot modules, not every policy lerobot ships."""

from __future__ import annotations

import subprocess
import sys

CHECK = """
import sys
import qgf_core.policy.frozen
from qgf_core.policy.loading import load_policy
load_policy(None, device="cpu")  # the shipped policy, with its saved processors
unused = sorted(m for m in sys.modules if m.startswith(("lerobot.policies.factory", "lerobot.policies.groot", "lerobot.policies.act",
                                                         "lerobot.policies.pi0", "lerobot.async_inference", "lerobot.robots.so_follower")))
print("UNUSED", unused)
from lerobot.policies import ACTConfig, make_policy  # the package itself still answers, running its __init__ now
import lerobot.policies
print("LATER", ACTConfig.__name__, callable(make_policy), lerobot.policies.get_policy_class("smolvla").__name__)
"""


def test_policy_layer_imports_only_smolvla_and_the_package_still_works():
    out = subprocess.run([sys.executable, "-c", CHECK], capture_output=True, text=True, timeout=300,
                         env={"HF_HUB_OFFLINE": "1", "PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1"})
    assert out.returncode == 0, out.stderr
    assert "UNUSED []" in out.stdout, out.stdout
    assert "LATER ACTConfig True SmolVLAPolicy" in out.stdout


def test_a_non_smolvla_checkpoint_is_named_before_parsing(tmp_path):
    import json

    import pytest

    from qgf_core.errors import QGFError
    from qgf_core.policy.loading import load_policy

    (tmp_path / "config.json").write_text(json.dumps({"type": "act"}))
    (tmp_path / "model.safetensors").write_bytes(b"")
    with pytest.raises(QGFError, match="holds a 'act' policy; qgf guides SmolVLA policies only"):
        load_policy(tmp_path, device="cpu")
