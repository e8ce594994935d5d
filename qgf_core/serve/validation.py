"""Checks on what a robot client sends, so a bad payload gets one clear sentence instead of a crash.

Three moments: `check_policy_config` (a malformed `RemotePolicyConfig`: its fields, actions_per_chunk,
the form of its features; INVALID_ARGUMENT) and `check_instructions` (features that do not fit the
served policy: cameras, state length; FAILED_PRECONDITION) when the client sends it, and
`check_observation` for every observation. Each returns a problem sentence or None; the server
turns a sentence into a gRPC INVALID_ARGUMENT answer and keeps serving.

The rule: an observation that passes `check_observation` produces a chunk. Everything the
prediction path reads (lerobot's `build_dataset_frame` over every announced observation feature,
the timestep and timestamp of the returned actions, `must_go`, the task, the qgf noise seed) is
checked here, so nothing is accepted at the door and then dropped in GetActions. Client text
echoed in a sentence is cut to `MAX_ECHO` characters.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np

from qgf_core.serve.safe_pickle import MAX_ECHO, short

STATE_KEY = "observation.state"
IMAGES_PREFIX = "observation.images."
OBS_PREFIX = "observation"
QGF_KEYS = ("qgf.noise_seed",)  # optional extras a qgf client may add to an observation
IMAGE_DTYPES = ("image", "video")
MAX_IMAGE_SIDE = 8192
MAX_FEATURES = 256
MAX_TASK_CHARS = 10_000
MAX_SEED = 2**63  # seeds and timesteps: non-negative and inside int64
MAX_ABS_STATE = 1e6
"""Default bound on every state value (robot units). Joint angles in rad or degrees, positions in mm and
encoder ticks fit; 1e30 does not (it reached the critic as Q = 2.7e28). `ServeConfig.max_abs_state` raises it."""
MAX_TIMESTAMP_S = 2.0**32
"""Default bound on an observation's timestamp: seconds since the epoch as `time.time()` gives them
(2**32 s is the year 2106); negative ones are refused. `ServeConfig.max_timestamp_s` changes it."""
POLICY_CONFIG_FIELDS = {"policy_type", "pretrained_name_or_path", "lerobot_features", "actions_per_chunk"}
POLICY_CONFIG_OPTIONAL = {"device", "rename_map"}
OBSERVATION_FIELDS = {"timestamp", "timestep", "observation"}
OBSERVATION_OPTIONAL = {"must_go"}

__all__ = ["MAX_ECHO", "announced_features", "check_instructions", "check_observation", "check_policy_config", "features_form_problem"]


def _is_int(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _fields_problem(obj: Any, required: set[str], optional: set[str], what: str) -> str | None:
    fields = set(getattr(obj, "__dict__", {}))
    missing, extra = sorted(required - fields), sorted(fields - required - optional)
    if missing:
        return f"The {what} lacks the fields {short(missing)}; build it with lerobot's constructor."
    if extra:
        return f"The {what} carries unknown fields {short(extra)}; send lerobot's own dataclass."
    return None


def check_policy_config(specs: Any, chunk_size: int) -> str | None:
    """A complete RemotePolicyConfig: strings where lerobot has strings, 1 <= actions_per_chunk <= chunk_size."""
    from lerobot.async_inference.helpers import RemotePolicyConfig

    if not isinstance(specs, RemotePolicyConfig):
        return f"The policy instructions are a {short(type(specs).__name__, 80)}, not a lerobot RemotePolicyConfig."
    problem = _fields_problem(specs, POLICY_CONFIG_FIELDS, POLICY_CONFIG_OPTIONAL, "RemotePolicyConfig")
    if problem:
        return problem
    for name in ("policy_type", "pretrained_name_or_path"):
        value = getattr(specs, name)
        if not isinstance(value, str) or not value.strip():
            return f"The policy instructions' {name} is {short(value)}; it must be a non-empty string."
    device = getattr(specs, "device", "cpu")
    if not isinstance(device, str):
        return f"The policy instructions' device is {short(device)}; it must be a string such as 'cpu'."
    rename_map = getattr(specs, "rename_map", None) or {}
    if not isinstance(rename_map, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in rename_map.items()):
        return f"The policy instructions' rename_map is {short(rename_map)}; it must map feature names to feature names (str -> str)."
    n = specs.actions_per_chunk
    if not _is_int(n) or not 1 <= int(n) <= chunk_size:
        return (
            f"The robot client asks for actions_per_chunk={short(n)}; this server returns 1 to {chunk_size} actions "
            f"per chunk (the policy's chunk size): pass --actions_per_chunk={chunk_size} or fewer."
        )
    return features_form_problem(specs.lerobot_features, rename_map)


def announced_features(lerobot_features: dict, rename_map: dict[str, str] | None = None) -> dict[str, dict]:
    """The client's features keyed by the policy's names (after its rename_map)."""
    rename_map = rename_map or {}
    return {rename_map.get(k, k): v for k, v in (lerobot_features or {}).items()}


def _feature_problem(key: str, ft: Any) -> str | None:
    """One announced observation feature, in the form lerobot's `hw_to_dataset_features` writes."""
    name = short(key, 80)
    if not isinstance(ft, dict):
        return f"Feature {name!r} is announced as a {short(type(ft).__name__, 80)}; send hw_to_dataset_features' dicts."
    dtype, shape = ft.get("dtype"), ft.get("shape")
    if not isinstance(dtype, str):
        return f"Feature {name!r} has dtype {short(dtype)}; it must be a string such as 'float32' or 'image'."
    if not isinstance(shape, (tuple, list)) or not all(_is_int(d) and d >= 0 for d in shape):
        return f"Feature {name!r} has shape {short(shape)}; it must be a tuple of non-negative integers."
    if dtype == "float32" and len(shape) == 1:
        names = ft.get("names")
        if not isinstance(names, (list, tuple)) or not all(isinstance(n, str) for n in names) or len(names) != shape[0]:
            return f"Feature {name!r} has names {short(names)}; it must list {shape[0]} value names (strings)."
    if dtype in IMAGE_DTYPES and (len(shape) != 3 or not all(1 <= d <= MAX_IMAGE_SIDE for d in shape[:2])):
        return f"Camera {name!r} is announced with shape {short(tuple(shape))}; cameras are (H, W, C) with 1 <= H, W <= {MAX_IMAGE_SIDE}."
    return None


def features_form_problem(lerobot_features: Any, rename_map: dict | None = None) -> str | None:
    """lerobot_features in the form `hw_to_dataset_features` writes (what lerobot's frame builder reads), or a sentence."""
    if not isinstance(lerobot_features, dict) or not lerobot_features:
        return "The policy instructions carry no lerobot_features; send the robot's features (hw_to_dataset_features of its observation_features)."
    if len(lerobot_features) > MAX_FEATURES:
        return f"The policy instructions announce {len(lerobot_features)} features; a robot has at most {MAX_FEATURES}."
    if not all(isinstance(k, str) for k in lerobot_features):
        return "The policy instructions' lerobot_features has keys that are not strings; send hw_to_dataset_features' dict."
    for key, ft in announced_features(lerobot_features, rename_map).items():
        if key.startswith(OBS_PREFIX):
            problem = _feature_problem(key, ft)
            if problem:
                return problem
    return None


def check_instructions(lerobot_features: Any, camera_keys: list[str], state_dim: int, rename_map: dict | None = None) -> str | None:
    """The announced features must be well formed and give every camera the policy uses and a state of the right length."""
    problem = features_form_problem(lerobot_features, rename_map)
    if problem:
        return problem
    features = announced_features(lerobot_features, rename_map)
    cams = [k for k in features if k.startswith(IMAGES_PREFIX)]
    missing = [k for k in camera_keys if k not in features]
    if missing:
        return (
            f"The robot announces cameras {short([c.removeprefix(IMAGES_PREFIX) for c in cams])} but the policy needs "
            f"{[c.removeprefix(IMAGES_PREFIX) for c in camera_keys]} (missing {[c.removeprefix(IMAGES_PREFIX) for c in missing]}); "
            "name the robot's cameras like the policy's, or pass a rename_map."
        )
    for key in camera_keys:
        ft = features[key]
        shape = tuple(ft["shape"])
        if ft["dtype"] not in IMAGE_DTYPES or shape[-1] != 3:
            return f"Camera {key.removeprefix(IMAGES_PREFIX)!r} is announced as {short(ft['dtype'], 40)} {shape}; the policy needs RGB images (H, W, 3)."
    state = features.get(STATE_KEY)
    if state is None:
        return f"The robot announces no {STATE_KEY}; the policy needs {state_dim} state values."
    names = list(state.get("names") or [])
    if state["dtype"] != "float32" or len(state["shape"]) != 1 or len(names) != state_dim:
        return f"The robot announces {len(names)} state values {short(names)}; the policy expects {state_dim}."
    return None


def _as_array(value: Any) -> np.ndarray | None:
    """A numpy view of a numpy array or torch tensor; None when numpy cannot hold it (a bfloat16 tensor)."""
    try:
        if hasattr(value, "detach"):  # a torch tensor
            value = value.detach().cpu().numpy()
        return np.asarray(value)
    except Exception:  # noqa: BLE001 - any conversion failure is the client's value
        return None


def _is_tensor(value: Any) -> bool:
    return type(value).__module__.startswith("torch") and hasattr(value, "detach")


def _number_problem(value: Any) -> str | None:
    """None when `value` is one real, finite number as float32 (a float, an int, a numpy or torch scalar)."""
    if isinstance(value, (bool, np.bool_)):
        return "a bool"
    if isinstance(value, numbers.Real) and not isinstance(value, np.ndarray):
        number = value
    elif isinstance(value, np.ndarray) or _is_tensor(value):
        arr = _as_array(value)
        if arr is None:
            return f"a {short(type(value).__name__, 80)} numpy cannot read"
        if arr.ndim != 0 or arr.dtype.kind not in "iuf":
            return f"an array of {arr.dtype} with shape {tuple(arr.shape)}"
        number = arr.item()
    else:
        return f"a {short(type(value).__name__, 80)}"
    try:
        with np.errstate(over="ignore", invalid="ignore"):
            as_f32 = np.float32(number)
    except (OverflowError, ValueError, TypeError):
        return f"{short(number)}, too large for a float32"
    if not math.isfinite(float(as_f32)):
        return f"{short(number)} (not finite as a float32)"
    return None


def check_observation(timed_observation: Any, lerobot_features: dict, camera_keys: list[str], rename_map: dict | None = None, *,
                      max_abs_state: float = MAX_ABS_STATE, max_timestamp_s: float = MAX_TIMESTAMP_S) -> str | None:
    """Every field the prediction path reads: timestep, timestamp, must_go, cameras, state values, task, seed.

    Bounds beyond the types: every state value within +-`max_abs_state`, the timestamp in [0,
    `max_timestamp_s`], and a `task` entry present (lerobot's robot client always sends one; "" means
    the policy's own instruction, which the server then uses explicitly)."""
    from lerobot.async_inference.helpers import TimedObservation

    if not isinstance(timed_observation, TimedObservation):
        return f"The payload is a {short(type(timed_observation).__name__, 80)}, not a lerobot TimedObservation."
    problem = _fields_problem(timed_observation, OBSERVATION_FIELDS, OBSERVATION_OPTIONAL, "TimedObservation")
    if problem:
        return problem
    step = timed_observation.timestep
    if not _is_int(step) or not 0 <= int(step) < MAX_SEED:
        return f"The observation's timestep is {short(step)}; it must be a non-negative integer (the robot client's step counter)."
    stamp = timed_observation.timestamp
    if isinstance(stamp, (bool, np.bool_)) or not isinstance(stamp, numbers.Real) or not math.isfinite(float(stamp)):
        return f"Observation #{step} has timestamp {short(stamp)}; it must be a finite number of seconds (time.time())."
    if not 0 <= float(stamp) <= max_timestamp_s:
        return (f"Observation #{step} has timestamp {float(stamp):g}; it must be seconds since the epoch as time.time() gives them, "
                f"from 0 to {max_timestamp_s:g} (ServeConfig.max_timestamp_s).")
    must_go = getattr(timed_observation, "must_go", False)
    if not isinstance(must_go, (bool, np.bool_)):
        return f"Observation #{step} has must_go {short(must_go)}; it must be True or False."
    obs = timed_observation.observation
    if not isinstance(obs, dict):
        return f"Observation #{step} is a {short(type(obs).__name__, 80)}; it must be the robot's observation dict."
    features = announced_features(lerobot_features, rename_map)
    inverse = {v: k for k, v in (rename_map or {}).items()}
    policy_cameras = set(camera_keys)
    for key, ft in features.items():
        if not key.startswith(OBS_PREFIX):
            continue
        raw_key = inverse.get(key, key)
        if ft["dtype"] in IMAGE_DTYPES:
            cam = raw_key.removeprefix(IMAGES_PREFIX)
            if cam not in obs:
                return f"Observation #{step} has no camera {cam!r}; the robot announced {short([k.removeprefix(IMAGES_PREFIX) for k in features if k.startswith(IMAGES_PREFIX)])}."
            value = obs[cam]
            if not isinstance(value, np.ndarray) and not _is_tensor(value):
                return f"Observation #{step} camera {cam!r} is a {short(type(value).__name__, 80)}; send the frame as a uint8 numpy array (H, W, 3)."
            img = _as_array(value)
            if img is None:
                return f"Observation #{step} camera {cam!r} is a tensor numpy cannot read; send the frame as a uint8 numpy array (H, W, 3)."
            if key in policy_cameras and img.dtype != np.uint8:
                return f"Observation #{step} camera {cam!r} has dtype {img.dtype}; send uint8 RGB images as lerobot cameras give them."
            want = tuple(ft["shape"])
            if img.shape != want:
                return f"Observation #{step} camera {cam!r} has shape {tuple(img.shape)}; the robot announced {want}."
        elif ft["dtype"] == "float32" and len(ft["shape"]) == 1:
            names = list(ft["names"])
            missing = [n for n in names if n not in obs]
            if missing:
                return f"Observation #{step} lacks state values {short(missing)}; the robot announced {short(names)}."
            for n in names:
                problem = _number_problem(obs[n])
                if problem:
                    return f"Observation #{step} state value {short(n, 80)!r} is {problem}; every state value must be finite and a single number."
                value = float(_as_array(obs[n]).item() if hasattr(obs[n], "shape") else obs[n])
                if not abs(value) <= max_abs_state:
                    return (f"Observation #{step} state value {short(n, 80)!r} is {value:g}, beyond this server's bound of +-{max_abs_state:g} "
                            "(robot units); send the robot's real state, or raise ServeConfig.max_abs_state for a robot whose units are larger.")
    if "task" not in obs:
        return (f"Observation #{step} has no task; send the instruction text under 'task' as lerobot's robot client does "
                "(an empty string asks for the policy's own instruction).")
    task = obs.get("task")
    if not isinstance(task, str):
        return f"Observation #{step} task is a {short(type(task).__name__, 80)}; it must be the instruction text."
    if isinstance(task, str) and len(task) > MAX_TASK_CHARS:
        return f"Observation #{step} task has {len(task)} characters; an instruction has at most {MAX_TASK_CHARS}."
    seed = obs.get("qgf.noise_seed")
    if seed is not None and (not _is_int(seed) or not 0 <= int(seed) < MAX_SEED):
        return f"Observation #{step} qgf.noise_seed is {short(seed)}; it must be an integer in [0, 2**63)."
    return None
