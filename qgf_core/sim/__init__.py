"""The built-in bottle-to-box simulator: MuJoCo scene, gymnasium env, scripted expert, rendering.

`import qgf_core.sim` stays light: `SimConfig` and `TASK` are plain Python, while `BottleToBoxEnv`
and `ScriptedExpert` (which import mujoco, after choosing the headless GL backend) load on first use.
The gymnasium id "qgf/BottleToBox-v0" is registered here, so `gym.make("qgf/BottleToBox-v0",
config=SimConfig(...))` works after importing this package.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from qgf_core.sim.configuration_sim import CAMERAS, PERTURBATIONS, TASK, SimConfig

if TYPE_CHECKING:
    from qgf_core.sim.env import BottleToBoxEnv
    from qgf_core.sim.expert import ExpertConfig, ScriptedExpert

GYM_ID = "qgf/BottleToBox-v0"
__all__ = ["CAMERAS", "GYM_ID", "PERTURBATIONS", "TASK", "BottleToBoxEnv", "ExpertConfig", "ScriptedExpert", "SimConfig"]

_LAZY = {"BottleToBoxEnv": "qgf_core.sim.env", "ScriptedExpert": "qgf_core.sim.expert", "ExpertConfig": "qgf_core.sim.expert"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'qgf_core.sim' has no attribute {name!r}")


def _register_gym() -> None:
    try:
        from gymnasium.envs.registration import register, registry
    except ImportError:  # gymnasium is a dependency; stay importable without it anyway
        return
    if GYM_ID not in registry:
        register(id=GYM_ID, entry_point="qgf_core.sim.env:BottleToBoxEnv", disable_env_checker=True)


_register_gym()
