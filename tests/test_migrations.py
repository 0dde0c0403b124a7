"""Saved world-model configs of version 1 load as version 2; removed options and unknown ones are refused."""

import dataclasses
import json
from pathlib import Path

import pytest
import torch

from roboflow4d.errors import RoboFlow4DError
from roboflow4d.model.config import MODEL_CONFIG_VERSION, ModelConfig, preset
from roboflow4d.model.goal.config import ReadoutConfig
from roboflow4d.model.migrations import rename_v1_weights

RECORDS = Path(__file__).parents[1] / "docs" / "results" / "flow_model"
DATA_FIELDS = ("num_points", "num_keyframes", "history", "history_first_frame", "teacher_dim")


def _v1(run: str) -> dict:
    """The version-1 model config a recorded run was trained with."""
    return json.loads((RECORDS / run / "train_config.json").read_text())["model"]


def _like_data(config: ModelConfig, saved: ModelConfig) -> ModelConfig:
    return config.replace(**{name: getattr(saved, name) for name in DATA_FIELDS})


def test_the_recorded_recipe_runs_load_as_their_presets():
    stack = ModelConfig.from_dict(_v1("stacks_kpg_p16"))
    assert stack == _like_data(preset("stack-goal"), stack)
    pick = ModelConfig.from_dict(_v1("pick300f_reader_sc"))  # trained before its readout was set
    recipe = preset("pick-goal")
    unread = dataclasses.replace(recipe.goal.reader, readout=ReadoutConfig())
    assert pick == _like_data(recipe.replace(goal=dataclasses.replace(recipe.goal, reader=unread)), pick)
    assert pick.config_version == MODEL_CONFIG_VERSION == 2
    # a version-2 config round-trips as itself
    assert ModelConfig.from_dict(dataclasses.asdict(recipe)) == recipe
    assert ModelConfig.from_dict(_v1("push_world_pm_hi")).goal is None


@pytest.mark.parametrize(("key", "value", "named"), [
    ("goal_reader_frame", "either", "goal_reader_frame='either'"),
    ("keypoint_glimpse_masks", 4, "keypoint_glimpse_masks=4"),
    ("goal_reader_peak", 2, "goal_reader_peak=2"),
])
def test_a_version_1_config_with_a_removed_option_is_refused_by_name(key, value, named):
    with pytest.raises(RoboFlow4DError, match=f"uses {named}, an option removed in config version 2"):
        ModelConfig.from_dict({**_v1("pick300f_reader_sc"), key: value})
    data = _v1("stacks_kpg_p16")
    data["diffusion"] = {**data["diffusion"], "goal_spread": 1.0}
    with pytest.raises(RoboFlow4DError, match="diffusion.goal_spread=1.0"):
        ModelConfig.from_dict(data)
    with pytest.raises(RoboFlow4DError, match="keypoints without a goal"):
        ModelConfig.from_dict({**_v1("stacks_kpg_p16"), "goal_from_keypoints": False})


def test_unknown_options_and_newer_versions_are_refused():
    data = dataclasses.asdict(preset("cpu-tiny"))
    with pytest.raises(RoboFlow4DError, match="unknown option.*no_such"):
        ModelConfig.from_dict({**data, "no_such": 1})
    with pytest.raises(RoboFlow4DError, match="newer than this roboflow4d's"):
        ModelConfig.from_dict({**data, "config_version": MODEL_CONFIG_VERSION + 1})


def test_version_1_weight_names_become_the_goal_modules():
    state = {"keypoints.net.0.weight": torch.zeros(1), "goal_reader.height.0.bias": torch.ones(1),
             "keypoint_goal.embed.0.weight": torch.zeros(2), "dit.out.weight": torch.zeros(3)}
    renamed = rename_v1_weights(state)
    assert sorted(renamed) == ["dit.out.weight", "goal.keypoints.net.0.weight", "goal.pointer.embed.0.weight",
                               "goal.reader.height.0.bias"]
    assert renamed["goal.reader.height.0.bias"] is state["goal_reader.height.0.bias"]


def test_the_reproductions_recorded_world_stages_are_still_the_current_preset():
    """The world records of docs/results/maniskill/ must still read as the current preset they name (a
    recipe's, or cpu-tiny), however old their config version, or `make reproduce-maniskill` would train every
    world model and arm again."""
    from roboflow4d.fileio import to_jsonable
    from roboflow4d.recipes import get_recipe
    from roboflow4d.reproduce.stages import _normalised

    records = sorted((RECORDS.parent / "maniskill").glob("*/world.json"))
    assert len(records) == 3
    for record in records:
        settings = json.loads(record.read_text())["settings"]
        recipe = settings["defaults"].get("recipe")
        current = to_jsonable(dataclasses.asdict(preset(get_recipe(recipe).preset if recipe else "cpu-tiny")))
        assert _normalised(settings)["defaults"]["preset"] == current, record
    # a world stage recorded by config version 1 (PushCube's was, with this very config) still migrates
    v1 = _v1("push_world_pm_hi")
    assert v1.get("config_version", 1) == 1
    old = {**json.loads(records[0].read_text())["settings"], "defaults": {"preset": v1}}
    assert _normalised(old)["defaults"]["preset"] == to_jsonable(dataclasses.asdict(preset("cpu-tiny")))

