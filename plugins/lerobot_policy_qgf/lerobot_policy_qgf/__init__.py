"""lerobot plugin: policy type "qgf", the frozen SmolVLA steered by a QGF critic.

lerobot's scripts call `register_third_party_plugins()`, which imports every installed distribution
named `lerobot_policy_*`; importing this one registers `QGFConfig` with `PreTrainedConfig`'s draccus
registry, so `--policy.path=<folder written by qgf export>` parses. lerobot then finds `QGFPolicy` in
the sibling `modeling_qgf` module and `make_qgf_pre_post_processors` in `processor_qgf` (its
`configuration_X -> modeling_X / processor_X` convention). Everything lives in `qgf_core.lerobot_policy`.
"""

from qgf_core.lerobot_policy.configuration_qgf import QGFConfig

__all__ = ["QGFConfig"]
