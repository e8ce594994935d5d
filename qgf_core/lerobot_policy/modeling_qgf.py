"""`QGFPolicy`: lerobot's `PreTrainedPolicy` interface over qgf's guided sampler (policy type "qgf").

Loading (`from_pretrained(folder)`, what `--policy.path=folder` does): the SmolVLA named in config.json
through `qgf_core.policy.loading.load_policy` (which resolves the checkpoint's relative VLM name), the critic
through `qgf_core.critic.artifact.load_critic(path, policy=frozen.identity)` (refused when it belongs to other
weights). Sampling (`predict_action_chunk`): the SmolVLA's own preprocessor (tokenizer, normalizer),
`FrozenPolicy.predict_chunk(batch, noise=..., guidance=..., critic=...)`, the SmolVLA's own
postprocessor: the call `qgf serve` and `qgf record` make. `select_action` keeps a queue of
`n_action_steps` actions per chunk, as SmolVLAPolicy does. With no critic, guidance disabled or
beta = inf, the result is the frozen SmolVLA's, bit for bit on the same noise.
"""

from __future__ import annotations

import os
from collections import deque
from pathlib import Path

import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import Tensor

from qgf_core.errors import QGFError
from qgf_core.lerobot_policy.configuration_qgf import POLICY_TYPE, QGFConfig


def resolve_part(name: str, folder: str | os.PathLike | None) -> str:
    """A part named in config.json: relative to the policy folder when it exists there, else as written."""
    if folder is not None and not Path(name).is_absolute() and (Path(folder) / name).exists():
        return str((Path(folder) / name).resolve())
    return name


class QGFPolicy(PreTrainedPolicy):
    """The frozen SmolVLA of `config.smolvla`, steered by the critic of `config.critic` (see module docstring)."""

    config_class = QGFConfig
    name = POLICY_TYPE

    def __init__(self, config: QGFConfig, **_ignored):  # make_policy may pass dataset_stats / dataset_meta
        super().__init__(config)
        from qgf_core.critic.artifact import load_critic
        from qgf_core.policy.loading import load_policy

        if not config.smolvla:
            raise QGFError("The qgf policy config names no frozen SmolVLA (field `smolvla`); write the folder with `qgf export`.")
        folder = config.pretrained_path
        self.frozen = load_policy(resolve_part(config.smolvla, folder), device=config.device)
        self.smolvla = self.frozen.policy  # a submodule, so lerobot's .to() / .eval() / parameters() reach it
        self.critic = None
        if config.critic:
            critic_dir = resolve_part(config.critic, folder)
            if not Path(critic_dir).is_dir():
                raise QGFError(f"Critic directory {config.critic} does not exist (relative names are read from the policy folder {folder}).")
            self.critic = load_critic(critic_dir, policy=self.frozen.identity, token_form=self.frozen.token_form, device=config.device)
        self.guidance = config.guidance if self.critic is not None else None
        self._generator = torch.Generator(device="cpu") if config.noise_seed is not None else None
        self.reset()

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config: QGFConfig | None = None, **kwargs) -> "QGFPolicy":
        """Load a policy folder: it holds no weights of its own, only the names of its parts."""
        folder = Path(pretrained_name_or_path)
        if not folder.is_dir():
            raise QGFError(f"qgf policy folder {pretrained_name_or_path} does not exist; write one with `qgf export`.")
        if config is None:
            config = QGFConfig.from_pretrained(folder)
        if config.pretrained_path is None:
            config.pretrained_path = folder
        policy = cls(config)
        policy.to(config.device)
        policy.eval()
        return policy

    def _save_pretrained(self, save_directory: Path, state_dict=None) -> None:
        self.config._save_pretrained(save_directory)  # no weights: the folder names the SmolVLA and the critic

    # ------------------------------------------------------------------ lerobot's policy interface

    def reset(self) -> None:
        """Called by lerobot at every episode start: empty the action queue, restart the noise stream if seeded."""
        self._queue: deque[Tensor] = deque(maxlen=self.config.n_action_steps)
        if self._generator is not None:
            self._generator.manual_seed(int(self.config.noise_seed))

    def get_optim_params(self) -> dict:
        return self.config.get_optimizer_preset()  # raises: nothing here is trained

    def forward(self, batch: dict[str, Tensor], **kwargs):
        return self.config.get_optimizer_preset()  # raises: nothing here is trained

    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None, **kwargs) -> Tensor:
        """(B, chunk_size, action_dim) actions in robot units for a lerobot batch (images float [0, 1] CHW).

        noise: (B, 50, max_action_dim) as SmolVLAPolicy takes it (x N rows for best-of-N); None draws it.
        """
        # lerobot runs policies under inference_mode, where no gradient exists; guidance needs d Q / d a.
        with torch.inference_mode(False):
            batch = {k: (v.clone() if isinstance(v, Tensor) else v) for k, v in batch.items()}  # out of inference mode
            noise = noise.clone() if noise is not None else None
            tasks = [batch.get("task")] if isinstance(batch.get("task"), str) else list(batch.get("task") or [])
            if not any(str(t).strip() for t in tasks):  # no instruction given: the policy's own, as qgf serve does
                batch["task"] = [self.frozen.task] * max(1, len(tasks))
            batch = self.frozen.preprocessor(batch)
            result = self.frozen.predict_chunk(batch, noise=noise, guidance=self.guidance, critic=self.critic, generator=self._generator)
            return self.frozen.unnormalize_actions(result.chunk)

    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None, **kwargs) -> Tensor:
        """One action (B, action_dim) per call; a new chunk when the queue of n_action_steps actions is empty."""
        if not self._queue:
            chunk = self.predict_action_chunk(batch, noise=noise)
            self._queue.extend(chunk.transpose(0, 1)[: self.config.n_action_steps])
        return self._queue.popleft()
