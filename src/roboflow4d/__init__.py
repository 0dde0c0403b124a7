"""roboflow4d: a lightweight flow world model for robot manipulation.

The library imports without any simulator; ManiSkill3 is imported inside :mod:`roboflow4d.envs.maniskill`.
"""

from roboflow4d.errors import RoboFlow4DError

__version__ = "0.1.0"
__all__ = ["RoboFlow4DError", "__version__"]
