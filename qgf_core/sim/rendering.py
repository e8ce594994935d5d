"""Headless rendering backend: pick MUJOCO_GL before mujoco is imported, and check that it works.

MuJoCo chooses its OpenGL platform once, when `mujoco` is first imported, from `MUJOCO_GL`; unset, it
cannot render without a display. So every module of qgf_core.sim that imports mujoco calls
`select_backend()` first. EGL (through Mesa's llvmpipe on a CPU machine, the GPU driver elsewhere) is
preferred; OSMesa is the fallback. A backend is probed in a short subprocess because a failed GL
platform cannot be swapped out inside the process that imported it; the choice is written to
`MUJOCO_GL`, so worker processes inherit it without probing again.

`make_renderer` gives a `mujoco.Renderer` that renders from whichever thread calls it (lerobot's
async robot client steps the robot from its control thread, not the thread that built it): an
EGL context can be current in only one thread, so it is released after building and after every
frame, and the next frame makes it current in its own thread.
"""

from __future__ import annotations

import functools
import os
import subprocess
import sys
import threading

BACKENDS = ("egl", "osmesa")
_PROBE = "import mujoco; c = mujoco.GLContext(8, 8); c.make_current(); c.free()"


def _probe(backend: str, timeout_s: float = 30.0) -> tuple[bool, str]:
    env = dict(os.environ, MUJOCO_GL=backend)
    env.pop("PYOPENGL_PLATFORM", None)  # mujoco sets it to match MUJOCO_GL
    try:
        proc = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=timeout_s)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return False, str(exc)
    lines = (proc.stderr or "").strip().splitlines()
    return proc.returncode == 0, (lines[-1] if lines else "")


def select_backend() -> str:
    """The MUJOCO_GL backend this process uses; chooses and sets it if mujoco is not imported yet."""
    chosen = os.environ.get("MUJOCO_GL", "").strip().lower()
    if "mujoco" in sys.modules:
        return chosen or "default"
    if not chosen:
        chosen = next((backend for backend in BACKENDS if _probe(backend)[0]), None)
        # Nothing works: keep EGL so that the error a user sees names the preferred backend.
        chosen = chosen or "egl"
        os.environ["MUJOCO_GL"] = chosen
    if chosen in BACKENDS:
        # mujoco sets PYOPENGL_PLATFORM on import and child processes inherit it; a stale value
        # from a parent that used the other backend would make PyOpenGL refuse this one.
        os.environ["PYOPENGL_PLATFORM"] = chosen
    return chosen


def _release_current_context() -> None:
    """Unbind this thread's GL context so another thread can make it current (EGL: else EGL_BAD_ACCESS)."""
    if os.environ.get("MUJOCO_GL", "").lower() != "egl":
        return  # OSMesa binds a context per call from any thread; GLFW windows stay where they are
    from mujoco import egl
    from OpenGL import EGL

    if egl.EGL_DISPLAY is not None:
        EGL.eglMakeCurrent(egl.EGL_DISPLAY, EGL.EGL_NO_SURFACE, EGL.EGL_NO_SURFACE, EGL.EGL_NO_CONTEXT)


@functools.lru_cache(maxsize=1)
def _portable_renderer_class():
    import mujoco

    class PortableRenderer(mujoco.Renderer):
        """`mujoco.Renderer` whose GL context is not left current in any thread between frames."""

        def __init__(self, *args, **kwargs):
            self._thread_lock = threading.Lock()  # one frame at a time, from whichever thread
            super().__init__(*args, **kwargs)
            _release_current_context()

        def render(self, *args, **kwargs):
            with self._thread_lock:
                try:
                    return super().render(*args, **kwargs)
                finally:
                    _release_current_context()

        def close(self) -> None:
            with self._thread_lock:
                super().close()  # binds the context in this thread only while freeing it

    return PortableRenderer


def make_renderer(model, height: int, width: int):
    """A `mujoco.Renderer` for `model` that may render from any thread (see the module docstring)."""
    return _portable_renderer_class()(model, height=height, width=width)


def _gl_renderer_name() -> str:
    """GL_RENDERER of the current context, e.g. "llvmpipe (LLVM 15.0.6, 256 bits)" on a CPU machine."""
    try:
        from OpenGL import GL

        name = GL.glGetString(GL.GL_RENDERER)
        return name.decode() if isinstance(name, bytes) else str(name or "")
    except Exception:  # noqa: BLE001 - only a detail for the report
        return ""
