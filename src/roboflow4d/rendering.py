"""Make SAPIEN find a Vulkan driver without the user sourcing anything.

`make` unpacks Mesa's CPU Vulkan driver (lavapipe) into ``<venv>/lavapipe`` on machines without a GPU Vulkan
driver (see ``scripts/setup_vulkan.sh``). :func:`configure_vulkan` points the Vulkan loader at it. It must run
before SAPIEN creates its render system, i.e. before the first ManiSkill environment is made; every adapter
that renders calls it. A ``VK_ICD_FILENAMES`` already set by the user is left alone.
"""

from __future__ import annotations

import ctypes
import json
import os
import sys
from pathlib import Path

_GPU_ICD_DIRS = (Path("/usr/share/vulkan/icd.d"), Path("/etc/vulkan/icd.d"))


def lavapipe_dir() -> Path:
    """Where the project's lavapipe lives (override with ``ROBOFLOW4D_LAVAPIPE``)."""
    return Path(os.environ.get("ROBOFLOW4D_LAVAPIPE", Path(sys.prefix) / "lavapipe"))


def has_gpu_vulkan_driver() -> bool:
    return any(any(d.glob("nvidia*.json")) for d in _GPU_ICD_DIRS if d.is_dir())


def configure_vulkan() -> str:
    """Select a Vulkan driver for this process; returns which one ("user", "gpu", "lavapipe" or "system")."""
    if os.environ.get("VK_ICD_FILENAMES"):
        return "user"
    if has_gpu_vulkan_driver():
        return "gpu"
    icd = lavapipe_dir() / "lvp_icd.json"
    if not icd.is_file():
        return "system"
    library = Path(json.loads(icd.read_text())["ICD"]["library_path"])
    libdir = library.parent
    os.environ["VK_ICD_FILENAMES"] = str(icd)
    os.environ["LD_LIBRARY_PATH"] = os.pathsep.join(
        p for p in (str(libdir), os.environ.get("LD_LIBRARY_PATH", "")) if p
    )
    # LD_LIBRARY_PATH is read by the dynamic linker at process start only; load lavapipe's newer libdrm now,
    # by path, so that the driver's dependency resolves to it when the Vulkan loader opens the driver.
    for name in ("libdrm.so.2", "libdrm_amdgpu.so.1"):
        if (libdir / name).exists():
            ctypes.CDLL(str(libdir / name), mode=ctypes.RTLD_GLOBAL)
    return "lavapipe"
