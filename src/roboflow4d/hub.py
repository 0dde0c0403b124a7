"""Pretrained weights for the encoders: from a local folder, or from the model hub when an option names a hub
id (``--vision-weights``, ``--text-weights``). Nothing else ever reaches the hub: a saved model folder holds
its encoders' architectures and weights, so loading one reads that folder alone."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from roboflow4d.errors import RoboFlow4DError

T = TypeVar("T")


def load_pretrained(load: Callable[[str], T], name: str, what: str) -> T:
    """``load(name)`` (a ``from_pretrained``) for a local folder or a hub id; a one-line error when neither
    gives the weights (no such folder, and the hub unreachable or without that id)."""
    local = Path(name).expanduser()
    if local.is_dir():
        return load(str(local))
    if not is_hub_id(name):  # written as a path: a mistyped folder must not become a download
        raise RoboFlow4DError(f"{what} weights {name!r}: no such folder; give the folder the weights were saved "
                              "in, or a model hub id such as facebook/dinov2-small")
    try:
        return load(name)
    except (OSError, ValueError) as err:  # transformers' errors for a missing repo, a failed download, offline
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise RoboFlow4DError(f"{what} weights {name!r}: no such local folder, and the model hub did not give "
                              f"them ({first[:160]}); download them where the hub is reachable and pass the "
                              "folder") from err


def is_hub_id(name: str) -> bool:
    """Whether ``name`` reads as a model hub id (``name`` or ``org/name``) rather than a path on this machine."""
    return (not name.startswith((".", "/", "~")) and name.count("/") <= 1 and "\\" not in name
            and Path(name).suffix != ".safetensors")
