"""Saved world-model configs of older versions, turned into the current one (``ModelConfig.from_dict``).

Version 1 (no ``config_version`` key) held the goal's options flat, 30 of them, among them options measured
worse and removed in version 2. A version-1 config that uses a removed option is refused with its name;
every other one loads as the model it was saved from (``ModelConfig.goal``), its weights renamed by
:func:`rename_v1_weights`. The last code that ran the removed options is commit e2d17b8.
"""

from __future__ import annotations

from roboflow4d.errors import RoboFlow4DError

# removed in version 2, with the value that leaves them off: any other value is refused
_REMOVED = {"keypoint_glimpse_masks": 0, "keypoint_oldest_frame": False, "goal_reader_height_context": False,
            "goal_reader_peak": 0, "goal_reader_start_glimpse": 0}
_REMOVED_DIFFUSION = {"goal_spread": 0.0, "goal_assign_sigma": 0.0, "lambda_goal_views": 1.0}
_GOAL = ("table_keypoints", "keypoint_plane_z", "keypoint_image_size", "keypoint_heights", "keypoint_glimpse",
         "goal_from_keypoints", "goal_reader", "goal_reader_frame", "goal_reader_offset", "goal_reader_maps",
         "goal_reader_glimpse_jitter", "goal_reader_glimpse_at_goal", "goal_reader_glimpse_spread",
         "goal_reader_fallback_peak", "goal_reader_start_height", "goal_reader_start_views")
_GOAL_DIFFUSION = ("lambda_goal", "goal_teacher_forcing", "goal_teacher_error", "lambda_goal_pixel",
                   "lambda_goal_height")
# version-1 weight names -> version 2's
_RENAMED_MODULES = {"keypoints.": "goal.keypoints.", "keypoint_goal.": "goal.pointer.", "goal_reader.": "goal.reader."}


def _removed(key: str, value) -> RoboFlow4DError:
    return RoboFlow4DError(f"this model uses {key}={value!r}, an option removed in config version 2 (it measured "
                           "worse; see docs/results/flow_model.md): it cannot be loaded by this version")


def migrate_model_v1(data: dict) -> dict:
    """A version-1 ModelConfig dict -> version 2's (the goal's options into ``goal``)."""
    data, diffusion = dict(data), dict(data.get("diffusion", {}))
    for key, off in _REMOVED.items():
        if (value := data.pop(key, off)) != off:
            raise _removed(key, value)
    for key, off in _REMOVED_DIFFUSION.items():
        if (value := diffusion.pop(key, off)) != off:
            raise _removed(f"diffusion.{key}", value)
    old = {key: data.pop(key) for key in _GOAL if key in data}
    old.update({key: diffusion.pop(key) for key in _GOAL_DIFFUSION if key in diffusion})
    data["diffusion"] = diffusion
    data["goal"] = _goal_v2(old)
    return data


def _goal_v2(old: dict) -> dict | None:
    keypoints = old.get("table_keypoints", 0)
    if not keypoints:
        if old.get("lambda_goal", 0.0):
            raise _removed("diffusion.lambda_goal (a goal head without keypoints)", old["lambda_goal"])
        return None
    if not old.get("goal_from_keypoints", False):
        raise _removed("table_keypoints (keypoints without a goal read from them)", keypoints)
    goal = {"keypoints": keypoints, "plane_z": old.get("keypoint_plane_z", 0.02),
            "image_size": old.get("keypoint_image_size", 0), "keypoint_heights": old.get("keypoint_heights", False),
            "glimpse": old.get("keypoint_glimpse", 0), "lambda_goal": old.get("lambda_goal", 0.0),
            "teacher_forcing": old.get("goal_teacher_forcing", 0.0),
            "teacher_error": old.get("goal_teacher_error", 0.0), "reader": None}
    if old.get("goal_reader", False):
        checks = {"goal_reader_frame": (old.get("goal_reader_frame", "start"), "oldest"),
                  "goal_reader_glimpse_at_goal": (old.get("goal_reader_glimpse_at_goal", False), True)}
        for key, (value, kept) in checks.items():
            if value != kept:
                raise _removed(key, value)
        if old.get("goal_reader_maps", 0) < 1:
            raise _removed("goal_reader_maps (one map modulated by the condition)", 0)
        if not old.get("lambda_goal_height", 0.0):
            raise _removed("diffusion.lambda_goal_height (a height trained by the goal's error alone)", 0.0)
        goal["reader"] = {
            "offset": old.get("goal_reader_offset", (0.0, 0.0, 0.0)), "maps": old["goal_reader_maps"],
            "glimpse_jitter": old.get("goal_reader_glimpse_jitter", 0.0),
            "lambda_pixel": old.get("lambda_goal_pixel", 0.1), "lambda_height": old["lambda_goal_height"],
            # version 1 could train that head without the goal views (goal_reader_start_views); that changes
            # only how it trains, so such a model loads, and plans, as it was saved
            "start_head": old.get("goal_reader_start_height", False),
            "readout": {"glimpse_spread": old.get("goal_reader_glimpse_spread", 0.0),
                        "fallback_peak": old.get("goal_reader_fallback_peak", 0.0)}}
    return goal


def rename_v1_weights(state: dict) -> dict:
    """A version-1 model's state dict with its goal modules' names as version 2 has them."""
    renamed = {}
    for name, tensor in state.items():
        for old, new in _RENAMED_MODULES.items():
            if name.startswith(old):
                name = new + name[len(old):]
                break
        renamed[name] = tensor
    return renamed
