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


def test_override_sets_nested_options_with_their_types_and_names_unknown_ones():
    from roboflow4d.config import override
    from roboflow4d.model.config import ModelConfig

    config = override(ModelConfig(), ["vision.patch=4", "depth=6", "use_alignment=false", "vision_weights=org/x"])
    assert (config.vision.patch, config.depth, config.use_alignment) == (4, 6, False)
    assert config.vision_weights == "org/x" and config.siglip.patch == 8
    with pytest.raises(RoboFlow4DError, match="no such option; options here: .*patch"):
        override(ModelConfig(), ["vision.size=3"])
    with pytest.raises(RoboFlow4DError, match="expects key=value"):
        override(ModelConfig(), ["depth"])
    with pytest.raises(RoboFlow4DError, match="must be divisible"):
        override(ModelConfig(), ["heads=5"])  # the config's own checks still run
