"""The chunk critic Q(s, z, a), its IQL training, and the deployed artifact.

Importing this package is cheap; torch is imported when a model, loss or loader is first used:

    from qgf_core.critic import load_critic
    critic = load_critic("data/critics/c1", policy=identity, token_form="connector-unscaled")
    q = critic(state, tokens, actions)          # (B,) for one member, (B, K) for an ensemble
"""

from __future__ import annotations

import importlib

from qgf_core.critic.configuration_critic import CriticConfig, IQLConfig

_LAZY = {
    "ChunkCritic": "modeling_critic",
    "ValueModel": "modeling_critic",
    "CriticEnsemble": "modeling_critic",
    "build_critic": "modeling_critic",
    "build_value": "modeling_critic",
    "expectile_loss": "iql",
    "td_target": "iql",
    "soft_update": "iql",
    "iql_step": "iql",
    "IQLMember": "iql",
    "train_critic": "trainer",
    "TrainResult": "trainer",
    "save_critic": "artifact",
    "load_critic": "artifact",
    "read_critic_config": "artifact",
    "critic_identity": "artifact",
}

__all__ = ["CriticConfig", "IQLConfig", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(f"qgf_core.critic.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'qgf_core.critic' has no attribute {name!r}")
