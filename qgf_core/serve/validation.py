"""Checks on what a robot client sends, so a bad payload gets one clear sentence instead of a crash.

Two moments: `check_instructions` when the client announces its features (cameras, state names)
and `check_observation` for every observation. Both return a problem sentence or None; the server
turns a sentence into a gRPC INVALID_ARGUMENT answer and keeps serving.
"""

from __future__ import annotations

from typing import Any

import numpy as np

STATE_KEY = "observation.state"
IMAGES_PREFIX = "observation.images."
QGF_KEYS = ("qgf.noise_seed",)  # optional extras a qgf client may add to an observation


def announced_features(lerobot_features: dict, rename_map: dict[str, str] | None = None) -> dict[str, dict]:
    """The client's features keyed by the policy's names (after its rename_map)."""
    rename_map = rename_map or {}
    return {rename_map.get(k, k): v for k, v in (lerobot_features or {}).items()}


def check_instructions(lerobot_features: Any, camera_keys: list[str], state_dim: int, rename_map: dict | None = None) -> str | None:
    """The announced features must give every camera the policy uses and a state of the right length."""
    if not isinstance(lerobot_features, dict) or not lerobot_features:
        return "The policy instructions carry no lerobot_features; send the robot's features (hw_to_dataset_features of its observation_features)."
    features = announced_features(lerobot_features, rename_map)
    cams = [k for k in features if k.startswith(IMAGES_PREFIX)]
    missing = [k for k in camera_keys if k not in features]
    if missing:
        return (
            f"The robot announces cameras {[c.removeprefix(IMAGES_PREFIX) for c in cams]} but the policy needs "
            f"{[c.removeprefix(IMAGES_PREFIX) for c in camera_keys]} (missing {[c.removeprefix(IMAGES_PREFIX) for c in missing]}); "
            "name the robot's cameras like the policy's, or pass a rename_map."
        )
    for key in camera_keys:
        shape = tuple(features[key].get("shape", ()))
        if len(shape) != 3 or shape[-1] != 3:
            return f"Camera {key.removeprefix(IMAGES_PREFIX)!r} is announced with shape {shape}; the policy needs RGB images (H, W, 3)."
    state = features.get(STATE_KEY)
    if state is None:
        return f"The robot announces no {STATE_KEY}; the policy needs {state_dim} state values."
    names = list(state.get("names") or [])
    if len(names) != state_dim:
        return f"The robot announces {len(names)} state values {names}; the policy expects {state_dim}."
    return None


def _as_array(value: Any) -> np.ndarray:
    if hasattr(value, "detach"):  # a torch tensor
        value = value.detach().cpu().numpy()
    return np.asarray(value)


def check_observation(timed_observation: Any, lerobot_features: dict, camera_keys: list[str], rename_map: dict | None = None) -> str | None:
    """Cameras present, uint8 (H, W, 3) images of the announced size, every state value a finite number."""
    from lerobot.async_inference.helpers import TimedObservation

    if not isinstance(timed_observation, TimedObservation):
        return f"The payload is a {type(timed_observation).__name__}, not a lerobot TimedObservation."
    obs = timed_observation.get_observation()
    step = timed_observation.get_timestep()
    if not isinstance(obs, dict):
        return f"Observation #{step} is a {type(obs).__name__}; it must be the robot's observation dict."
    features = announced_features(lerobot_features, rename_map)
    inverse = {v: k for k, v in (rename_map or {}).items()}
    for key in camera_keys:
        raw_key = inverse.get(key, key).removeprefix(IMAGES_PREFIX)
        if raw_key not in obs:
            return f"Observation #{step} has no camera {raw_key!r}; the policy needs {[c.removeprefix(IMAGES_PREFIX) for c in camera_keys]}."
        img = _as_array(obs[raw_key])
        if img.dtype != np.uint8:
            return f"Observation #{step} camera {raw_key!r} has dtype {img.dtype}; send uint8 RGB images as lerobot cameras give them."
        want = tuple(features[key]["shape"])
        if img.shape != want:
            return f"Observation #{step} camera {raw_key!r} has shape {tuple(img.shape)}; the robot announced {want}."
    names = list(features[STATE_KEY]["names"])
    missing = [n for n in names if n not in obs]
    if missing:
        return f"Observation #{step} lacks state values {missing}; the robot announced {names}."
    for n in names:
        v = _as_array(obs[n])
        if v.size != 1 or not np.issubdtype(v.dtype, np.number):
            return f"Observation #{step} state value {n!r} is {v.dtype} of shape {tuple(v.shape)}; it must be one number."
        if not np.isfinite(v.astype(np.float64)).all():
            return f"Observation #{step} state value {n!r} is {v.reshape(-1)[0]}; every state value must be finite."
    task = obs.get("task")
    if task is not None and not isinstance(task, str):
        return f"Observation #{step} task is a {type(task).__name__}; it must be the instruction text."
    seed = obs.get("qgf.noise_seed")
    if seed is not None and not isinstance(seed, (int, np.integer)):
        return f"Observation #{step} qgf.noise_seed is {seed!r}; it must be an integer."
    return None
