"""Import lerobot's SmolVLA without importing every policy lerobot ships.

`lerobot/policies/__init__.py` imports the configuration class of every policy (ACT, diffusion, GR00T,
pi0, X-VLA, ...) and `lerobot.policies.factory`, which imports GR00T's processor and with it much of
`transformers`' processing code; Python runs it before any submodule, so `import
lerobot.policies.smolvla.modeling_smolvla` paid for all of them. `lean_policies()` registers
`lerobot.policies` as a package whose `__init__` has not run yet: submodules import as usual (SmolVLA,
its processor, `lerobot.policies.factory` when something asks for it), and the first attribute asked of
the package itself (`from lerobot.policies import make_policy`, `lerobot.policies.ACTConfig`) runs the
real `__init__` in place, so nothing that uses the package can tell the difference.

It does nothing when `lerobot.policies` is already imported (inside a lerobot script, for example).
"""

from __future__ import annotations

import importlib.util
import sys
import types


class _DeferredPackage(types.ModuleType):
    """A package module whose `__init__` runs on the first attribute it does not have."""

    def __getattr__(self, name: str):
        namespace = self.__dict__
        if not name.startswith("__") and not namespace.get("_qgf_init_done"):
            namespace["_qgf_init_done"] = True
            spec = namespace["__spec__"]
            code = spec.loader.get_code(spec.name)
            exec(code, namespace)  # the package's own __init__, in its own namespace
            if name in namespace:
                return namespace[name]
        raise AttributeError(f"module {self.__name__!r} has no attribute {name!r}")


def lean_policies() -> None:
    """Make `lerobot.policies` a package whose `__init__` runs only when something asks the package for a name."""
    if "lerobot.policies" in sys.modules:
        return
    spec = importlib.util.find_spec("lerobot.policies")
    if spec is None or spec.submodule_search_locations is None or spec.loader is None:
        return
    module = _DeferredPackage(spec.name)
    module.__spec__, module.__loader__, module.__file__ = spec, spec.loader, spec.origin
    module.__path__, module.__package__ = list(spec.submodule_search_locations), spec.name
    sys.modules[spec.name] = module
    import lerobot

    lerobot.policies = module
