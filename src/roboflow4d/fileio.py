"""Writing files so that a crash or an interrupt never leaves a half-written one behind."""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

TMP_SUFFIX = ".tmp"
_tmp_names = itertools.count()


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it to ``path`` only if the block finishes.

    The temporary name is this writer's own (process id and a counter), so two processes writing the same
    file never write into one temporary file: the last to finish wins, and each result is whole."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}-{next(_tmp_names)}{TMP_SUFFIX}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


@contextlib.contextmanager
def new_folder(path: str | Path) -> Iterator[Path]:
    """Yield a temporary folder beside ``path`` to fill; it takes the name ``path`` only if the block finishes,
    and is removed if it fails, so ``path`` is either complete or absent. ``path`` must be new or empty."""
    import shutil

    from roboflow4d.errors import RoboFlow4DError

    path = Path(path)
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise RoboFlow4DError(f"{path} exists and is not empty: give a new --out")
    partial = path.with_name(path.name + ".partial")
    if partial.exists():  # left by a killed run
        shutil.rmtree(partial)
    partial.mkdir(parents=True)
    try:
        yield partial
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    if path.exists():
        path.rmdir()
    partial.rename(path)


def write_json(path: str | Path, data: Any) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(to_jsonable(data), indent=2, sort_keys=True) + "\n")


def output_folder(path: str | Path) -> Path:
    """``path`` as a folder a command writes into: made if missing; refused (one line) when it is a file or
    cannot be written, before any work."""
    from roboflow4d.errors import RoboFlow4DError

    path = Path(path)
    if path.exists() and not path.is_dir():
        raise RoboFlow4DError(f"--out {path} is a file; give a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".write-test.{os.getpid()}{TMP_SUFFIX}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise RoboFlow4DError(f"cannot write into {path} ({err.strerror or err}); give a folder you can write") from err
    return path


def output_file(path: str | Path) -> Path:
    """``path`` as a file a command writes: refused (one line) when it is a folder or its folder cannot be
    written, before any work."""
    from roboflow4d.errors import RoboFlow4DError

    path = Path(path)
    if path.is_dir():
        raise RoboFlow4DError(f"--out {path} is a folder; give a file name")
    blocked = next((p for p in path.parents if p.exists()), None)  # the nearest part of the path that is there
    if blocked is not None and not blocked.is_dir():
        raise RoboFlow4DError(f"--out {path} lies under {blocked}, which is a file; give a path in a folder")
    output_folder(path.parent)
    return path


def file_digest(path: str | Path) -> str:
    """The first 16 hex digits of a file's SHA-256: what names a model's weights in the records."""
    import hashlib

    digest = hashlib.sha256()
    with Path(path).open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()[:16]


def refuse_other_inputs(path: str | Path, inputs: dict, legacy: tuple[str, ...] = (),
                        added: tuple[str, ...] = ()) -> None:
    """Before a command writes its record to ``path``: refuse when a record there was made from other
    ``inputs`` (the record's ``"inputs"``; for a record from before it had them, its ``legacy`` fields), so a
    result is never replaced by one on other data. A re-run on the same inputs may replace its own. ``added``:
    inputs recorded only since a later version (e.g. a weights digest), compared where a record has them."""
    from roboflow4d.errors import RoboFlow4DError

    path = Path(path)
    if path.is_dir():
        raise RoboFlow4DError(f"--out {path} is a folder; give a file name, e.g. {path / 'eval.json'}")
    output_file(path)  # a folder that cannot be written is refused now, before the work
    if not path.exists():
        return
    try:
        previous = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise RoboFlow4DError(f"--out {path} exists and is not a results file ({err}); give another --out") from err
    now = to_jsonable(inputs)
    earlier = previous.get("inputs") if isinstance(previous, dict) else None
    if earlier is None and isinstance(previous, dict):
        earlier = {k: previous[k] for k in legacy if k in previous}
        now = {k: v for k, v in now.items() if k in earlier}
    now = {k: v for k, v in now.items() if k not in added or k in (earlier or {})}
    differ = sorted(k for k in set(now) | set(earlier or {}) if (earlier or {}).get(k) != now.get(k))
    if differ:
        detail = ", ".join(f"{k} {earlier.get(k)!r}" for k in differ)
        raise RoboFlow4DError(f"{path} holds a result of other inputs ({detail}); give another --out")


def to_jsonable(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return to_jsonable(dataclasses.asdict(value))
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_jsonable(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "tolist"):
        return value.tolist()
    return value


def provenance(command: list[str]) -> dict:
    """What a record says of how it was made: the command, the machine (CPU model and cores, GPU if any) and
    the date and time (UTC)."""
    import datetime
    import platform
    import shlex

    cpu = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        names = [line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                 if line.startswith("model name")]
        cpu = names[0] if names else cpu
    machine = f"{cpu}, {os.cpu_count()} cores"
    with contextlib.suppress(ImportError):
        import torch

        if torch.cuda.is_available():
            machine += f", {torch.cuda.get_device_name()}"
    return {"command": shlex.join(command), "machine": machine,
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
