"""Offline critic training: IQL (and the Monte-Carlo target) over the chunk store, critic quality, the critic list.

Above `qgf_core.chunks` (it reads the store through `chunks.dataset`), below the entry points:

    from qgf_core.critic_training.trainer import train_critic     # `qgf train`
    from qgf_core.critic_training.iql import iql_step               # the losses, one optimizer step
    from qgf_core.critic_training.quality import critic_quality   # AUROC, action spread on validation
    from qgf_core.critic_training.listing import list_critics     # `qgf critics`

The deployed critic it writes (configuration, model, artifact) is `qgf_core.critic`, a model layer that
recording and serving load without the training code.
"""
