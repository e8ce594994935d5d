"""lerobot's processor pair for policy type "qgf" (found by lerobot's configuration_X -> processor_X convention).

Only lerobot's scaffold steps: rename -> batch -> device before, device(cpu) after. Tokenizing and
(un)normalizing are the frozen SmolVLA's own processors, applied inside `QGFPolicy` (loaded from the
SmolVLA checkpoint with qgf's loader), so the statistics can never disagree with the weights and the
folder never copies them.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import (
    AddBatchDimensionProcessorStep,
    DeviceProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    RenameObservationsProcessorStep,
    make_policy_processor_pipelines,
)

from qgf_core.lerobot_policy.configuration_qgf import QGFConfig


def make_qgf_pre_post_processors(
    config: QGFConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[PolicyProcessorPipeline[dict[str, Any], dict[str, Any]], PolicyProcessorPipeline[PolicyAction, PolicyAction]]:
    """lerobot's rename / batch / device steps in, device(cpu) out; `dataset_stats` is not used (see module)."""
    return make_policy_processor_pipelines(
        input_steps=[RenameObservationsProcessorStep(rename_map={}), AddBatchDimensionProcessorStep(), DeviceProcessorStep(device=config.device)],
        output_steps=[DeviceProcessorStep(device="cpu")],
    )
