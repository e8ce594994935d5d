"""`QGFConfig`: lerobot policy type "qgf", a policy folder that names its parts instead of holding weights.

config.json of a folder written by `qgf export`:

    "type": "qgf"
    "smolvla": the frozen SmolVLA checkpoint directory (relative to the folder, or absolute) or a hub id
    "critic": the critic directory from `qgf train` (relative to the folder, or absolute); null: unguided
    "guidance": qgf_core.guidance.configuration_guidance.GuidanceConfig (beta, clip_norm, last_k_steps, ensemble_aggregation,
                ensemble_std_k, gate, gate_alpha, gate_m_min, best_of_n, best_of_n_guided, ...)
    "noise_seed": null (torch's global RNG, as stock SmolVLA) or a seed the noise generator is reset to
                  at every `reset()` (each lerobot episode), like `qgf record` reseeding per episode
    "n_action_steps": actions executed from each 50-step chunk before sampling the next
    "input_features" / "output_features": copied from the SmolVLA, so lerobot checks envs and robots

Every field can be overridden from lerobot's command line, e.g. `--policy.guidance.beta=4`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs.policies import PreTrainedConfig

from qgf_core.errors import QGFError
from qgf_core.guidance.configuration_guidance import GuidanceConfig

POLICY_TYPE = "qgf"


@PreTrainedConfig.register_subclass(POLICY_TYPE)
@dataclass
class QGFConfig(PreTrainedConfig):
    """The frozen SmolVLA `smolvla`, guided by the critic `critic` with `guidance` (see the module docstring)."""

    smolvla: str = ""  # frozen SmolVLA checkpoint dir (relative to the policy folder allowed) or hub id
    critic: str | None = None  # critic directory (relative to the policy folder allowed); None: the frozen policy
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)  # the knobs of `qgf serve` / `qgf record`
    noise_seed: int | None = None  # None: torch's global RNG; else reset to this seed at each episode start
    n_action_steps: int = 50  # actions executed per chunk (lerobot's replan schedule; qgf record: --replan-every)
    chunk_size: int = 50  # the SmolVLA's chunk length (informational; the SmolVLA decides)

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 1 <= self.n_action_steps <= self.chunk_size:
            raise QGFError(f"n_action_steps must be between 1 and the chunk size {self.chunk_size} (got {self.n_action_steps}).")

    # lerobot asks these of every policy type; a frozen, guided sampler has no training data layout.
    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> None:
        return None

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self):
        raise QGFError("A qgf policy is a frozen SmolVLA steered by a critic and is never trained; train the critic with `qgf train`.")

    def get_scheduler_preset(self):
        return None

    def validate_features(self) -> None:  # the SmolVLA validates its own features when it loads
        pass
