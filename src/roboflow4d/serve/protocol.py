"""The planner service's wire format: one binary websocket message per request and per reply, each a msgpack
map. Arrays travel as ``{"dtype", "shape", "data"}`` with ``data`` the raw little-endian bytes; nothing is
ever pickled.

A request: ``{"type": "plan", "id": int, "images": array (T, H, W, 3) uint8 (or float32 in [0, 1]),
"instruction": str, "query_points": array (N, 2) float32 or nil, "seed": int, "samples": int, "steps": int or
nil, "intrinsic": array (3, 3) or nil, "extrinsic": array (3, 4) or nil}``.
A reply: ``{"id": the request's, "ok": true, "plans": array (S, N, K, 3) float32, "seconds": float}`` or
``{"id", "ok": false, "status": 400 | 401 | 413 | 500, "error": str}``.
"""

from __future__ import annotations

import math

import msgpack
import numpy as np

from roboflow4d.model.plan_request import PlanRequest, RequestError

PROTOCOL_VERSION = 1
DTYPES = {"uint8": np.dtype("<u1"), "float32": np.dtype("<f4")}
MAX_REQUEST_BYTES = 16 * 2**20  # a history of a few 1024x1024 frames fits


def pack_array(array: np.ndarray) -> dict:
    array = np.ascontiguousarray(array)
    name = array.dtype.name
    if name not in DTYPES:
        raise ValueError(f"only {', '.join(DTYPES)} arrays travel, got {name}")
    return {"dtype": name, "shape": list(array.shape), "data": array.astype(DTYPES[name], copy=False).tobytes()}


def unpack_array(value, name: str) -> np.ndarray:
    """An array of a message, refused (a :class:`RequestError` naming ``name``) unless whole and well formed."""
    if not isinstance(value, dict) or set(value) != {"dtype", "shape", "data"}:
        raise RequestError(f"{name} must be an array: a map of dtype, shape and data (raw little-endian bytes)")
    dtype, shape, data = value["dtype"], value["shape"], value["data"]
    if dtype not in DTYPES:
        raise RequestError(f"{name}: dtype {dtype!r} is not one of {', '.join(DTYPES)}")
    if (not isinstance(shape, list) or len(shape) > 8
            or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape)):
        raise RequestError(f"{name}: shape must be a list of at most 8 non-negative integers, got {shape!r}")
    if not isinstance(data, bytes):
        raise RequestError(f"{name}: data must be binary")
    expected = math.prod(shape) * DTYPES[dtype].itemsize
    if len(data) != expected:
        raise RequestError(f"{name}: shape {shape} of {dtype} is {expected} bytes, the data has {len(data)}")
    return np.frombuffer(data, DTYPES[dtype]).reshape(shape).astype(DTYPES[dtype].newbyteorder("="))


def encode(message: dict) -> bytes:
    return msgpack.packb(message, use_bin_type=True)


def decode(data) -> dict:
    if not isinstance(data, bytes):
        raise RequestError("send binary msgpack messages, not text")
    try:
        message = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except (ValueError, msgpack.UnpackException) as err:  # truncated or not msgpack at all
        raise RequestError(f"the message is not whole msgpack ({type(err).__name__}): {err}") from err
    if not isinstance(message, dict):
        raise RequestError("a message is a msgpack map")
    return message


def request_message(request: PlanRequest, request_id: int) -> dict:
    optional = {name: None if getattr(request, name) is None else pack_array(getattr(request, name))
                for name in ("query_points", "intrinsic", "extrinsic")}
    return {"type": "plan", "id": request_id, "images": pack_array(request.images),
            "instruction": request.instruction, "seed": int(request.seed), "samples": int(request.num_samples),
            "steps": request.steps, **optional}


REQUEST_KEYS = {"type", "id", "images", "instruction", "query_points", "seed", "samples", "steps", "intrinsic",
                "extrinsic"}


def parse_request(message: dict) -> PlanRequest:
    """The request a message holds (its contents are checked against the model by ``check_request``)."""
    unknown = set(message) - REQUEST_KEYS
    if unknown:
        raise RequestError(f"unknown request keys {', '.join(sorted(map(str, unknown)))}; a request has "
                           f"{', '.join(sorted(REQUEST_KEYS))}")
    if message.get("type") != "plan":
        raise RequestError(f"unknown request type {message.get('type')!r}: the service answers 'plan'")
    for key in ("images", "instruction"):
        if key not in message:
            raise RequestError(f"a plan request needs {key!r}")
    if not isinstance(message["instruction"], str):
        raise RequestError("the instruction must be a string")
    integers = {"seed": message.get("seed", 0), "samples": message.get("samples", 1)}
    if message.get("steps") is not None:
        integers["steps"] = message["steps"]
    for key, value in integers.items():
        if not isinstance(value, int) or isinstance(value, bool):
            raise RequestError(f"{key} must be an integer, got {value!r}")
    optional = {name: None if message.get(name) is None else unpack_array(message[name], name)
                for name in ("query_points", "intrinsic", "extrinsic")}
    return PlanRequest(unpack_array(message["images"], "images"), message["instruction"], optional["query_points"],
                       seed=integers["seed"], num_samples=integers["samples"], steps=integers.get("steps"),
                       intrinsic=optional["intrinsic"], extrinsic=optional["extrinsic"])


def request_id(message: dict) -> int | None:
    value = message.get("id")
    return value if isinstance(value, int) and not isinstance(value, bool) else None
