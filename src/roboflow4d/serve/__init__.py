"""The planner as a network service: ``roboflow4d serve`` (:mod:`.server`) and its client (:mod:`.client`), which
the loop, ``eval --planner ws://...`` and ``plan --planner ws://...`` use in place of a model in this process."""

from __future__ import annotations

from pathlib import Path

from roboflow4d.errors import RoboFlow4DError


def is_planner_url(value) -> bool:
    """Whether a ``--planner`` value names a served planner rather than a model folder."""
    return isinstance(value, str) and value.startswith(("ws://", "wss://"))


def read_token(path: str | Path | None) -> str | None:
    """The secret of a --token-file (None without one); a token too short to be a secret is refused."""
    if path is None:
        return None
    try:
        token = Path(path).read_text().strip()
    except OSError as err:
        raise RoboFlow4DError(f"cannot read the token file {path}: {err}") from err
    if len(token) < 16:
        raise RoboFlow4DError(f"the token in {path} has {len(token)} characters; use at least 16 (e.g. the output "
                              "of `python -c 'import secrets; print(secrets.token_urlsafe())'`)")
    return token
