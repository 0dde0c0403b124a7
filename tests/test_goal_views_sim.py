"""Goal views on real PickCube-v1 data: the first frame rendered again with the goal sphere elsewhere."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import torch
from tiny import READER_TINY as VIEWS_TINY
from tiny import START_TINY, TINY

from roboflow4d.config import FlowConfig
from roboflow4d.data.dataset import FlowDataset
from roboflow4d.data.flows import make_flows
from roboflow4d.data.goal_views import (
    GoalViewDataset,
    GoalViewsConfig,
    carry_frames,
    draw_frames,
    draw_seeds,
    make_goal_views,
)
from roboflow4d.errors import RoboFlow4DError

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def pick_more_demos(tmp_path_factory):
    """A second PickCube-v1 demo (seed 1)."""
    from roboflow4d.config import CollectConfig
    from roboflow4d.data.collect import collect

    out = tmp_path_factory.mktemp("pick_more")
    assert len(collect(CollectConfig(env_id="PickCube-v1", num_demos=1, seed=1), out, progress=False).kept) == 1
    return out


@pytest.fixture(scope="module")
def pick_first_frame_flows(pick_demos, pick_more_demos, tmp_path_factory):
    """Two PickCube-v1 episodes, one held out, with the episode's first frame oldest in every history."""
    out = tmp_path_factory.mktemp("views") / "pick_first.h5"
    make_flows([pick_demos, pick_more_demos], out, FlowConfig(val_fraction=0.5, first_frame=True), progress=False)
    with h5py.File(out) as f:
        assert sorted(g.attrs["split"] for g in f["episodes"].values()) == ["train", "val"]
    return out


def _view_index(markers: np.ndarray, marker: torch.Tensor) -> int:
    """Which of an episode's views (by their ``markers``, V, 3) has this ``marker``."""
    return int(np.flatnonzero((markers == marker.numpy()).all(1))[0])


def _train_episode(flows) -> str:
    with h5py.File(flows) as f:
        return next(k for k, g in f["episodes"].items() if g.attrs["split"] == "train")


@pytest.fixture(scope="module")
def pick_views(pick_first_frame_flows, pick_demos, pick_more_demos):
    out = pick_first_frame_flows.with_name("views.h5")
    report = make_goal_views(pick_first_frame_flows, [pick_demos, pick_more_demos], out,
                             GoalViewsConfig(views=3, seed=0), progress=False)
    return out, report


def test_a_goal_view_is_the_first_frame_with_only_the_sphere_moved(pick_views, pick_first_frame_flows):
    out, report = pick_views
    assert (report.episodes, report.views) == (1, 3)
    assert report.recorded_max_diff <= 2  # the reset renders the recorded first frame
    episode = _train_episode(pick_first_frame_flows)
    with h5py.File(out) as f, h5py.File(pick_first_frame_flows) as flows:
        assert list(f["episodes"]) == [episode]  # the held-out episode has none
        group = f[f"episodes/{episode}"]
        views, markers, own = group["rgb"][()], group["marker"][()], group.attrs["marker"]
        assert (group["frame_t"][()] == 0).all()
        first = flows[f"episodes/{episode}/rgb"][0]
        assert group.attrs["name"] == flows[f"episodes/{episode}"].attrs["name"]
    assert views.shape == (3, *first.shape) and views.dtype == np.uint8
    # drawn from PickCube's prior: xy within 10 cm of the spawn centre, z up to 30 cm above the cube's centre
    assert np.all(np.abs(markers[:, :2]) <= 0.1 + 1e-6) and np.all((markers[:, 2] >= 0.02) & (markers[:, 2] <= 0.32))
    assert np.linalg.norm(markers - own, axis=1).min() > 1e-3 and len(np.unique(markers[:, 0])) == 3
    for view in views:
        changed = np.abs(view.astype(int) - first).max(-1) > 0
        # the sphere leaves one place and appears at another; nothing else changes
        assert 10 < changed.sum() < 0.05 * changed.size
    # the draws are fixed by the seeds
    np.testing.assert_array_equal(draw_seeds(GoalViewsConfig(views=3, seed=0), 5),
                                  draw_seeds(GoalViewsConfig(views=3, seed=0), 5))
    assert (draw_seeds(GoalViewsConfig(views=3, seed=1), 5) != draw_seeds(GoalViewsConfig(views=3, seed=0), 5)).any()


@pytest.fixture(scope="module")
def pick_carry_views(pick_first_frame_flows, pick_demos, pick_more_demos):
    out = pick_first_frame_flows.with_name("carry_views.h5")
    report = make_goal_views(pick_first_frame_flows, [pick_demos, pick_more_demos], out,
                             GoalViewsConfig(views=3, seed=0, frame="carry"), progress=False)
    return out, report


def test_a_carry_view_is_a_replayed_frame_of_the_last_task_with_only_the_sphere_moved(pick_carry_views,
                                                                                      pick_first_frame_flows):
    out, report = pick_carry_views
    assert (report.episodes, report.views) == (1, 3)
    assert report.recorded_max_diff <= 2  # the replay renders the recorded frames
    episode = _train_episode(pick_first_frame_flows)
    with h5py.File(out) as f, h5py.File(pick_first_frame_flows) as flows:
        assert json.loads(f.attrs["config"])["frame"] == "carry"
        group = f[f"episodes/{episode}"]
        views, markers, frame_t, seed = group["rgb"][()], group["marker"][()], group["frame_t"][()], group.attrs["seed"]
        assert np.linalg.norm(markers - group.attrs["marker"], axis=1).min() > 1e-3
        recorded = flows[f"episodes/{episode}/rgb"][()]
        columns = flows["episode"][()], flows["segment"][()], flows["start_t"][()]
        mine = columns[0] == int(episode)
        carry = carry_frames(*columns, int(episode))
    # the start frames of the episode's samples of its last task, the grasp and carry
    assert len(carry) > 3 and set(carry) == set(columns[2][mine & (columns[1] == 1)])
    assert set(frame_t) <= set(carry) and (frame_t > 0).all()
    np.testing.assert_array_equal(frame_t, draw_frames(GoalViewsConfig(views=3, seed=0, frame="carry"), seed, carry))
    moved = []
    for view, t in zip(views, frame_t, strict=True):
        changed = (np.abs(view.astype(int) - recorded[t]).max(-1) > 0).sum()
        assert changed < 0.05 * view[..., 0].size  # the sphere alone moves
        moved.append(changed)
    assert max(moved) > 10
    with pytest.raises(RoboFlow4DError, match="--frame must be one of first, carry"):
        GoalViewsConfig(frame="last")


def test_each_sample_gets_a_view_of_its_episode_and_the_carry_follows_the_sphere(pick_views, pick_first_frame_flows):
    out, _ = pick_views
    dataset = GoalViewDataset(pick_first_frame_flows, out, "train")
    plain = FlowDataset(pick_first_frame_flows, "train")
    with h5py.File(pick_first_frame_flows) as f:
        segment = f["segment"][()][dataset.indices]
    assert set(segment.tolist()) == {0, 1}  # reach, then grasp and carry
    episode = _train_episode(pick_first_frame_flows)
    with h5py.File(out) as f:
        views, markers = f[f"episodes/{episode}/rgb"][()], f[f"episodes/{episode}/marker"][()]
    chosen = []
    for item in range(len(dataset)):
        sample = dataset[item]
        assert bool(sample["goal_follows_marker"]) == (segment[item] == 1)  # the last task ends at the sphere
        index = _view_index(markers, sample["view_marker"])
        torch.testing.assert_close(sample["view_image"], torch.from_numpy(views[index]).permute(2, 0, 1) / 255.0)
        torch.testing.assert_close(sample["flow"], plain[item]["flow"])
        chosen.append(index)
    assert len(set(chosen)) > 1
    # the same epoch gives the same views, another epoch others
    again = [_view_index(markers, dataset[i]["view_marker"]) for i in range(len(dataset))]
    assert again == chosen
    dataset.set_epoch(1)
    later = [_view_index(markers, dataset[i]["view_marker"]) for i in range(len(dataset))]
    assert later != chosen


def test_with_carry_views_a_sample_also_gets_one_of_its_episodes_carry_frames(pick_views, pick_carry_views,
                                                                             pick_first_frame_flows):
    (views, _), (carry, _) = pick_views, pick_carry_views
    dataset = GoalViewDataset(pick_first_frame_flows, views, "train", carry)
    plain = GoalViewDataset(pick_first_frame_flows, views, "train")
    episode = _train_episode(pick_first_frame_flows)
    with h5py.File(carry) as f:
        images, markers = f[f"episodes/{episode}/rgb"][()], f[f"episodes/{episode}/marker"][()]
    chosen = []
    for item in range(len(dataset)):
        sample = dataset[item]
        torch.testing.assert_close(sample["view_image"], plain[item]["view_image"])  # the same first-frame view
        index = _view_index(markers, sample["start_view_marker"])
        torch.testing.assert_close(sample["start_view_image"], torch.from_numpy(images[index]).permute(2, 0, 1) / 255.0)
        chosen.append(index)
    assert len(set(chosen)) > 1
    with pytest.raises(RoboFlow4DError, match="holds views of the 'carry' frames, not of the 'first' ones"):
        GoalViewDataset(pick_first_frame_flows, carry, "train")
    with pytest.raises(RoboFlow4DError, match="holds views of the 'first' frames, not of the 'carry' ones"):
        GoalViewDataset(pick_first_frame_flows, views, "train", views)


def test_goal_views_refuse_files_they_do_not_fit(pick_views, pick_demos, push_demos, tmp_path):
    out, _ = pick_views
    no_first = tmp_path / "pick.h5"
    make_flows([pick_demos], no_first, FlowConfig(val_fraction=0.0), progress=False)
    with pytest.raises(RoboFlow4DError, match="without --first-frame"):
        make_goal_views(no_first, [pick_demos], tmp_path / "v.h5", GoalViewsConfig(views=1), progress=False)
    push = tmp_path / "push.h5"
    make_flows([push_demos], push, FlowConfig(val_fraction=0.0, first_frame=True), progress=False)
    with pytest.raises(RoboFlow4DError, match="training episodes are in none of the demo folders"):
        make_goal_views(push, [pick_demos], tmp_path / "v.h5", GoalViewsConfig(views=1), progress=False)
    with pytest.raises(RoboFlow4DError, match="has no goal marker"):
        make_goal_views(push, [push_demos], tmp_path / "v.h5", GoalViewsConfig(views=1), progress=False)
    assert not (tmp_path / "v.h5").exists()  # nothing half-written
    with pytest.raises(RoboFlow4DError, match="does not fit"):
        GoalViewDataset(push, out, "train")
    with pytest.raises(RoboFlow4DError, match="does not exist"):
        GoalViewDataset(push, tmp_path / "none.h5", "train")
    with pytest.raises(RoboFlow4DError, match="is not a goal views file .* make it with `roboflow4d goal-views"):
        GoalViewDataset(push, push, "train")  # a flow file is not a views file
    with pytest.raises(RoboFlow4DError, match="--views must be at least 1"):
        GoalViewsConfig(views=0)


def test_train_flow_learns_from_goal_views_and_keeps_to_them_on_resume(pick_views, pick_first_frame_flows, tmp_path):

    from roboflow4d.model.train import TrainConfig, train_flow

    out, _ = pick_views
    config = TrainConfig(steps=4, batch_size=4, warmup=1, save_every=2, eval_every=2, log_every=1)
    run = tmp_path / "run"
    train_flow(pick_first_frame_flows, run, VIEWS_TINY, config, goal_views=out, progress=False, stop_after=2)
    first = json.loads((run / "metrics.jsonl").read_text().splitlines()[0])
    assert first["view_pixel"] > 0 and first["view_height"] >= 0
    assert json.loads((run / "train_config.json").read_text())["goal_views"] == str(out)
    with pytest.raises(RoboFlow4DError, match="other goal views"):
        train_flow(pick_first_frame_flows, run, VIEWS_TINY, config, progress=False)
    train_flow(pick_first_frame_flows, run, VIEWS_TINY, config, goal_views=out, progress=False)
    assert len((run / "metrics.jsonl").read_text().splitlines()) == 4
    with pytest.raises(RoboFlow4DError, match="--goal-views trains a goal reader"):
        train_flow(pick_first_frame_flows, tmp_path / "b", TINY, config, goal_views=out, progress=False)


def test_train_flow_trains_the_start_frames_head_on_carry_views(pick_views, pick_carry_views, pick_first_frame_flows,
                                                                tmp_path):

    from roboflow4d.model.train import TrainConfig, train_flow

    (views, _), (carry, _) = pick_views, pick_carry_views
    model_config = START_TINY
    config = TrainConfig(steps=2, batch_size=8, warmup=1, save_every=2, eval_every=2, log_every=1)
    run = tmp_path / "run"
    train_flow(pick_first_frame_flows, run, model_config, config, goal_views=views, start_views=carry, progress=False)
    first = json.loads((run / "metrics.jsonl").read_text().splitlines()[0])
    assert first["start_view_height"] > 0 and first["view_height"] >= 0
    assert json.loads((run / "train_config.json").read_text())["start_views"] == str(carry)
    with pytest.raises(RoboFlow4DError, match="other goal views"):
        train_flow(pick_first_frame_flows, run, model_config, config, goal_views=views, progress=False)
    with pytest.raises(RoboFlow4DError, match="--start-views trains the start frame's glimpse head"):
        train_flow(pick_first_frame_flows, tmp_path / "b", VIEWS_TINY, config, goal_views=views, start_views=carry,
                   progress=False)
    with pytest.raises(RoboFlow4DError, match="it needs --goal-views"):
        train_flow(pick_first_frame_flows, tmp_path / "b", model_config, config, start_views=carry, progress=False)
