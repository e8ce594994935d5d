"""The built-in bottle-to-box simulator: MuJoCo scene, gymnasium env, scripted expert, rendering.

`import qgf_core.sim` stays light: import what you use from its module (`configuration_sim.SimConfig`
and `TASK` are plain Python; `env.BottleToBoxEnv` and `expert.ScriptedExpert` import mujoco, after
choosing the headless GL backend).
The gymnasium id "qgf/BottleToBox-v0" is registered here, so `gym.make("qgf/BottleToBox-v0",
config=SimConfig(...))` works after importing this package.
"""

from __future__ import annotations

GYM_ID = "qgf/BottleToBox-v0"


def _register_gym() -> None:
    try:
        from gymnasium.envs.registration import register, registry
    except ImportError:  # gymnasium is a dependency; stay importable without it anyway
        return
    if GYM_ID not in registry:
        register(id=GYM_ID, entry_point="qgf_core.sim.env:BottleToBoxEnv", disable_env_checker=True)


_register_gym()
