"""lerobot plugin: `--env.type=qgf_bottle_box`, the qgf bottle-to-box simulator as a lerobot env.

`lerobot-eval` calls `register_third_party_plugins()`, which imports every installed distribution named
`lerobot_env_*`; importing this one registers `BottleToBoxEnvConfig` under "qgf_bottle_box". Everything
lives in `qgf_core.sim.lerobot_env`.
"""

from qgf_core.sim.lerobot_env import BottleToBoxEnvConfig

__all__ = ["BottleToBoxEnvConfig"]
