import pytest

from roboflow4d.config import CollectConfig, FlowConfig, TrackConfig, config_from_dict
from roboflow4d.errors import RoboFlow4DError


def test_zero_demos_is_refused_with_the_option_name():
    with pytest.raises(RoboFlow4DError, match="--num-demos must be at least 1"):
        CollectConfig(num_demos=0)


def test_num_points_above_candidates_is_refused():
    with pytest.raises(RoboFlow4DError, match="num_candidates"):
        FlowConfig(num_points=50, tracks=TrackConfig(num_candidates=10))


def test_nested_config_round_trips_through_a_dict():
    import dataclasses

    config = FlowConfig(num_points=8, tracks=TrackConfig(method="mesh", num_candidates=64))
    assert config_from_dict(FlowConfig, dataclasses.asdict(config)) == config
