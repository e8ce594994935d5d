"""Unpickling that cannot run code: what `qgf serve` uses for every payload a robot client sends.

lerobot's async-inference protocol pickles its messages (a `RemotePolicyConfig`, then one
`TimedObservation` per observation). A plain `pickle.loads` calls whatever callable the payload
names, so a crafted payload runs code in the server. `safe_loads` resolves every global the payload
names against an allow-list of what that protocol carries and refuses anything else before it is
called or built:

- lerobot's `TimedObservation`, `RemotePolicyConfig` and `TimedAction` dataclasses;
- numpy arrays, scalars and dtypes (numpy 1.x and 2.x module names), through wrappers that refuse
  the few argument forms that would allocate memory the payload does not contain;
- torch tensors through torch's own `_rebuild_tensor_v2`, their storage loaded with
  `torch.load(weights_only=True)` (torch's own restricted unpickler), never the stock
  `_load_from_bytes`, which unpickles with `weights_only=False`;
- plain builtins (`set`, `frozenset`, `complex`, `bytes`/`bytearray` from data, `OrderedDict`), and
  protocol 0/1's `copyreg._reconstructor` for the three lerobot dataclasses only (TimedAction: replies
  our client reads).

The payload may set attributes (pickle's BUILD) only on fresh instances of those data classes,
never on a class, function or shared singleton, so it cannot rewire a class for later payloads.
A numpy dtype is only ever what numpy itself pickles for a plain (non-structured) dtype: built from
its type string, and its BUILD state must be exactly the canonical state numpy writes for that type
in the given byte order. Anything else (flags such as NPY_ITEM_REFCOUNT on uint8, another item size
or alignment, fields, a subarray, another state version) is refused: numpy trusts a dtype's state,
and a forged one broke later array operations (internal errors, a hang at exit).
Any refusal or unpickling failure is a `RefusedPayload` whose message is one sentence of bounded
length; the server answers it with INVALID_ARGUMENT.
"""

from __future__ import annotations

import io
import pickle  # nosec B403 - only the restricted Unpickler below ever loads client data
import warnings
from collections import OrderedDict
from functools import lru_cache
from typing import Any, Callable

MAX_ECHO = 200  # characters of client-chosen text echoed in a refusal


class RefusedPayload(Exception):
    """A payload that is not one of the protocol's messages; the message is the sentence to answer with."""


def short(value: Any, limit: int = MAX_ECHO) -> str:
    """`repr`-like text of client data, cut to `limit` characters (a 1 MB string must not become a 1 MB error)."""
    text = value if isinstance(value, str) else repr(value)
    if len(text) > limit:
        text = text[:limit] + f"... ({len(text)} characters)"
    # One line: a numpy array's repr spans several, and a refusal is one sentence.
    return " ".join(text.split()) if any(c in text for c in "\n\r\t\x0b\x0c") else text


class _NdarrayToken:
    """Stands for `numpy.ndarray` inside a payload: `_reconstruct` accepts it, nothing can call it.

    Calling the real class (`ndarray(shape, dtype=object)`) would fill memory the payload never sent.
    """

    __slots__ = ()

    def __repr__(self) -> str:
        return "numpy.ndarray"


_NDARRAY = _NdarrayToken()


class _ObjectToken:
    """Stands for `object` (protocol 0/1 pickles name it as the base of `copyreg._reconstructor`)."""

    __slots__ = ()


_OBJECT = _ObjectToken()


def _guarded(builder: Callable, what: str) -> Callable:
    """bytes / bytearray from data only: `bytes(10**12)` would allocate a terabyte from 20 bytes of payload."""

    def build(*args):
        if args and isinstance(args[0], int):
            raise RefusedPayload(f"it asks for {what}({short(args[0])}), memory the payload does not contain")
        return builder(*args)

    return build


def _encode(text, encoding="latin1", errors="strict"):
    """`_codecs.encode` as pickle protocol 2 uses it (str -> bytes in latin-1), and nothing else."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise RefusedPayload(f"it calls _codecs.encode with encoding {short(encoding)}; pickle only uses latin1")
    return text.encode("latin1", errors)


@lru_cache(maxsize=1)
def _allowed() -> dict[tuple[str, str], Any]:
    import numpy as np
    import torch
    from lerobot.async_inference.helpers import RemotePolicyConfig, TimedAction, TimedObservation
    from torch._utils import _rebuild_tensor_v2

    try:
        from numpy._core import multiarray, numeric
    except ImportError:  # numpy 1.x
        from numpy.core import multiarray, numeric

    def reconstruct(subtype, shape, dtype):
        if subtype is not _NDARRAY:
            raise RefusedPayload("it rebuilds an array of a type other than numpy.ndarray")
        return multiarray._reconstruct(np.ndarray, shape, dtype)

    def dtype(obj, align=False, copy=True):
        # Only the type strings numpy pickles (structured specs are lists/dicts: never in the protocol).
        if not isinstance(obj, str) or len(obj) > 16:
            raise RefusedPayload(f"it builds a numpy dtype from {short(type(obj).__name__, 80)} {short(obj, 80)}, not from a type string")
        # Always a new dtype object: the payload's BUILD must not rewrite numpy's shared float64 descriptor.
        return np.dtype(obj, bool(align), True)

    def scalar(dt, data=None):
        if not isinstance(dt, np.dtype):
            raise RefusedPayload("it builds a numpy scalar without a dtype")
        if dt.hasobject:
            return multiarray.scalar(dt, data)
        if not isinstance(data, bytes) or len(data) != dt.itemsize:
            raise RefusedPayload(f"it builds a numpy {short(str(dt), 80)} scalar from {short(type(data).__name__, 80)} data of the wrong size")
        return multiarray.scalar(dt, data)

    def load_storage(data):
        # The stock torch.storage._load_from_bytes is torch.load(weights_only=False): a second, unrestricted unpickler.
        if not isinstance(data, (bytes, bytearray)):
            raise RefusedPayload("it gives a torch storage that is not bytes")
        with warnings.catch_warnings():  # torch warns about the pickle protocol of a malformed storage
            warnings.simplefilter("ignore")
            try:
                return torch.load(io.BytesIO(data), weights_only=True, map_location="cpu")
            except pickle.UnpicklingError:  # torch's restricted unpickler refused a global: nothing ran
                raise RefusedPayload("its torch tensor storage names something torch's weights-only loader refuses") from None

    def reconstructor(cls, base, state):
        # Protocol 0/1 dataclass instances: copyreg._reconstructor(cls, object, None) is object.__new__(cls).
        if cls not in (TimedObservation, TimedAction, RemotePolicyConfig) or base is not _OBJECT or state is not None:
            raise RefusedPayload("it calls copyreg._reconstructor on something other than a lerobot message")
        return object.__new__(cls)

    allowed: dict[tuple[str, str], Any] = {
        ("copyreg", "_reconstructor"): reconstructor,
        ("builtins", "object"): _OBJECT,
        ("lerobot.async_inference.helpers", "TimedObservation"): TimedObservation,
        ("lerobot.async_inference.helpers", "RemotePolicyConfig"): RemotePolicyConfig,
        ("lerobot.async_inference.helpers", "TimedAction"): TimedAction,  # a server's reply, read by our client
        ("numpy", "ndarray"): _NDARRAY,
        ("numpy", "dtype"): dtype,
        ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor_v2,
        ("torch.storage", "_load_from_bytes"): load_storage,
        ("collections", "OrderedDict"): OrderedDict,
        ("builtins", "set"): set,
        ("builtins", "frozenset"): frozenset,
        ("builtins", "complex"): complex,
        ("builtins", "bytes"): _guarded(bytes, "bytes"),
        ("builtins", "bytearray"): _guarded(bytearray, "bytearray"),
        ("_codecs", "encode"): _encode,
    }
    for module in ("numpy.core.multiarray", "numpy._core.multiarray"):  # what numpy 1.x and 2.x clients write
        allowed[(module, "_reconstruct")] = reconstruct
        allowed[(module, "scalar")] = scalar
    for module in ("numpy.core.numeric", "numpy._core.numeric"):
        allowed[(module, "_frombuffer")] = numeric._frombuffer
    return allowed


@lru_cache(maxsize=1)
def _buildable() -> tuple[type, ...]:
    """Types whose fresh instances a payload may fill in (pickle BUILD): the data, never classes or functions."""
    import numpy as np
    import torch
    from lerobot.async_inference.helpers import RemotePolicyConfig, TimedAction, TimedObservation

    return (TimedObservation, TimedAction, RemotePolicyConfig, np.ndarray, np.dtype, torch.Tensor, OrderedDict)


def _check_dtype_state(dt, state) -> None:
    """Refuse a dtype BUILD whose state is not numpy's own canonical state for that dtype (in the state's byte order)."""
    if not isinstance(state, tuple) or len(state) != 8 or state[0] != 3 or state[1] not in ("<", ">", "|", "="):
        raise RefusedPayload(f"it sets the state of a numpy {short(str(dt), 40)} dtype to {short(state, 120)}, which numpy never pickles")
    canonical = dt.newbyteorder(state[1]) if state[1] in "<>" else dt
    try:
        same = state == canonical.__reduce__()[2]
    except Exception:  # noqa: BLE001 - a state that cannot even be compared is not numpy's
        same = False
    if same is not True:
        raise RefusedPayload(f"it sets the state of a numpy {short(str(dt), 40)} dtype to {short(state, 120)}, not numpy's own for that type")


class RestrictedUnpickler(pickle._Unpickler):  # the pure-Python Unpickler, so that its BUILD can be checked too
    """`pickle.Unpickler` whose globals come only from `_allowed()` and whose BUILD touches only fresh data.

    Failures raise `RefusedPayload` with a clause ("it refers to os.system, ..."); `safe_loads` makes the sentence.
    """

    dispatch = dict(pickle._Unpickler.dispatch)

    def find_class(self, module: str, name: str):
        module = {"__builtin__": "builtins", "copy_reg": "copyreg"}.get(module, module)  # protocol 0-2 names
        found = _allowed().get((module, name))
        if found is None:
            raise RefusedPayload(f"it refers to {short(module, 80)}.{short(name, 80)}, which lerobot's protocol never sends")
        return found

    def persistent_load(self, pid):
        raise RefusedPayload("it uses a persistent id, which lerobot's protocol never sends")

    def load_build(self):
        inst = self.stack[-2]  # [..., inst, state]
        if isinstance(inst, type) or not isinstance(inst, _buildable()):
            raise RefusedPayload(f"it sets attributes on a {short(type(inst).__name__, 80)}, which lerobot's protocol never does")
        import numpy as np

        if isinstance(inst, np.dtype):
            _check_dtype_state(inst, self.stack[-1])
        pickle._Unpickler.load_build(self)

    dispatch[pickle.BUILD[0]] = load_build


def safe_loads(data: bytes, what: str = "payload") -> Any:
    """Unpickle `data` through `RestrictedUnpickler`; any failure is a one-sentence `RefusedPayload`.

    `what` names the message in the sentence ("policy instructions", "observation").
    """
    if not isinstance(data, (bytes, bytearray, memoryview)) or not len(data):
        raise RefusedPayload(f"Refused the {what}: it is empty; send a pickled lerobot message.")
    try:
        return RestrictedUnpickler(io.BytesIO(data)).load()
    except RefusedPayload as exc:
        raise RefusedPayload(f"Refused the {what}: {exc}; nothing in it was run.") from None
    except RecursionError:
        raise RefusedPayload(f"Refused the {what}: it is nested too deeply to be a lerobot message.") from None
    except MemoryError:
        raise RefusedPayload(f"Refused the {what}: unpickling it needs more memory than this server has.") from None
    except Exception as exc:  # noqa: BLE001 - any other failure is a malformed payload
        raise RefusedPayload(f"Refused the {what}: it could not be unpickled ({type(exc).__name__}: {short(str(exc), 120)}).") from None
