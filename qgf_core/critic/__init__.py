"""The deployable chunk critic Q(s, z, a): its configuration, model and the artifact on disk.

Import the module that defines what you use (this package re-exports nothing, so the layer contract in
pyproject.toml sees every import):

    from qgf_core.critic.artifact import load_critic
    critic = load_critic("data/critics/c1", policy=identity, token_form="connector-unscaled")
    q = critic(state, tokens, actions)          # (B,) for one member, (B, K) for an ensemble

`configuration_critic` is plain Python; `modeling_critic` imports torch; `artifact` imports torch and
safetensors inside the functions that read or write weights. Training the critic lives one layer up,
in `qgf_core.critic_training`, because it reads the chunk store.
"""
