"""qgf_core: the library behind the `qgf` command (Guided Action Flow for a frozen SmolVLA).

Importing this package is cheap: heavy libraries (torch, lerobot, mujoco) are imported inside the
modules that need them, never here.
"""

__version__ = "0.1.0"
