"""`qgf doctor`'s rendering check: build the scene's env and render both cameras once.

Beside `rendering` rather than in it: the env imports the rendering backend, and this check builds an env.
The env is imported inside the check, after the backend is chosen, so a broken GL stack is one line of
the report rather than an import error.
"""

from __future__ import annotations

import time

from qgf_core.sim.rendering import BACKENDS, _gl_renderer_name, _probe, select_backend


def check_rendering(size: int = 64) -> dict:
    """Render both cameras of the scene once: {"ok", "backend", "detail"} for `qgf doctor`."""
    backend = select_backend()  # before mujoco is imported: it reads MUJOCO_GL once
    try:
        import numpy as np

        from qgf_core.sim.configuration_sim import SimConfig
        from qgf_core.sim.env import BottleToBoxEnv

        env = BottleToBoxEnv(SimConfig(image_size=size))
        try:
            obs, _ = env.reset(seed=0)
            start = time.perf_counter()
            frames = 20
            for _ in range(frames // 2):
                env.render_cameras()
            ms = (time.perf_counter() - start) / frames * 1000
            context = getattr(getattr(env, "_renderer", None), "_gl_context", None)
            if context is not None and hasattr(context, "as_current"):
                with context.as_current():  # released after every frame: bind it to ask for its name
                    gl = _gl_renderer_name()
            else:
                gl = _gl_renderer_name()
        finally:
            env.close()
        images = obs["pixels"]
        blank = [name for name, img in images.items() if int(np.ptp(img)) == 0]
        if blank:
            return {"ok": False, "backend": backend, "detail": f"camera(s) {blank} rendered a blank image"}
        detail = f"{len(images)} cameras at {size}x{size}, {ms:.1f} ms/frame" + (f" ({gl})" if gl else "")
        return {"ok": True, "backend": backend, "detail": detail}
    except Exception as exc:  # noqa: BLE001 - doctor reports any failure as one line
        others = [b for b in BACKENDS if b != backend]
        hint = f"; MUJOCO_GL={others[0]} may work" if others and _probe(others[0])[0] else ""
        return {"ok": False, "backend": backend, "detail": f"{type(exc).__name__}: {exc}{hint}"}
