"""The simulator as a lerobot `EnvConfig` ("qgf_bottle_box"), so lerobot's own scripts can use it.

Importing this module registers the config with lerobot's draccus choice registry. The installed
plugin distribution `lerobot_env_qgf_bottle_box` (plugins/) imports it, and lerobot's scripts import
installed `lerobot_env_*` distributions at start, so `lerobot-eval --env.type=qgf_bottle_box ...` works
as it is.
`make_env(cfg, n_envs)` then builds `gym.make("qgf/BottleToBox-v0", config=SimConfig(...))` vectors.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from qgf_core.sim import GYM_ID

from qgf_core.sim.configuration_sim import TASK, SimConfig


@EnvConfig.register_subclass("qgf_bottle_box")
@dataclass
class BottleToBoxEnvConfig(EnvConfig):
    """lerobot view of `SimConfig`: the fields a lerobot script may want to set from the command line."""

    task: str | None = TASK  # the language instruction (also `env.task_description`)
    fps: int = 15  # control steps per second
    image_size: int = 64  # camera images are image_size x image_size
    timeout_s: float = 180.0  # episode time limit (episode_length = timeout_s * fps steps)
    distractor: bool = False  # the yellow tape measure in the workspace
    perturbations: list[str] = field(default_factory=list)  # "distractor", "lighting", "table_texture"
    bottle_jitter_m: float = 0.04  # bottle placement variation (m)
    box_jitter_m: float = 0.04  # box placement variation (m)
    bottle_size_jitter: float = 0.0  # bottle radius and height scaled by 1 +- this per episode
    features: dict[str, PolicyFeature] = field(default_factory=dict)  # filled from image_size
    features_map: dict[str, str] = field(default_factory=dict)  # env keys -> policy feature keys

    def __post_init__(self) -> None:
        size = self.image_size
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(8,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(8,)),
            "pixels/body": PolicyFeature(type=FeatureType.VISUAL, shape=(size, size, 3)),
            "pixels/wrist": PolicyFeature(type=FeatureType.VISUAL, shape=(size, size, 3)),
        }
        self.features_map = {
            ACTION: ACTION,
            "agent_pos": OBS_STATE,
            "pixels/body": f"{OBS_IMAGES}.body",
            "pixels/wrist": f"{OBS_IMAGES}.wrist",
        }

    @property
    def package_name(self) -> str:
        return "qgf_core.sim"  # importing it registers GYM_ID

    @property
    def gym_id(self) -> str:
        return GYM_ID

    @property
    def episode_length(self) -> int:
        return int(round(self.timeout_s * self.fps))

    def sim_config(self) -> SimConfig:
        return SimConfig(
            image_size=self.image_size,
            fps=self.fps,
            timeout_s=self.timeout_s,
            distractor=self.distractor,
            perturbations=tuple(self.perturbations),
            bottle_jitter_m=self.bottle_jitter_m,
            box_jitter_m=self.box_jitter_m,
            bottle_size_jitter=self.bottle_size_jitter,
        )

    @property
    def gym_kwargs(self) -> dict:
        return {"config": self.sim_config()}
