"""The QGF-guided frozen SmolVLA as a lerobot policy type ("qgf"), for lerobot's own scripts.

A policy folder (written by `qgf export`, loaded with `--policy.path=<folder>`) holds no weights: its
config.json names the frozen SmolVLA checkpoint, the critic directory and the guidance configuration,
and lerobot's processor files. lerobot resolves the type through its conventions:

    configuration_qgf.QGFConfig   registered with PreTrainedConfig's draccus registry as "qgf"
    modeling_qgf.QGFPolicy        found by get_policy_class (configuration_X -> modeling_X)
    processor_qgf                 make_qgf_pre_post_processors (configuration_X -> processor_X)
    export.write_policy_folder    what `qgf export` calls

The sampling is `qgf_core.policy.frozen.FrozenPolicy.predict_chunk` with `qgf_core.critic.artifact.load_critic`'s critic,
the same guided sampler `qgf serve` and `qgf record` run. Importing this package is cheap; its modules
import lerobot and torch. The installed distribution `lerobot_policy_qgf` (plugins/) imports
`configuration_qgf`, so lerobot's scripts know the type without the user importing anything.
"""
