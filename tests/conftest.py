"""Shared fixtures. Simulator data is made once per test session, on the real ManiSkill3 tasks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from roboflow4d.config import CollectConfig

# Every tensor in the suite is tiny: extra threads only add synchronisation (10x slower on a busy machine).
torch.set_num_threads(1)

# The fixtures below run the real simulator: a test that uses one (directly or through another fixture) is a
# simulator test, and carries the `sim` marker whatever its file says (`make test-fast` leaves them out).
SIM_FIXTURES = {"push_demos", "pick_demos", "push_flows"}


def pytest_collection_modifyitems(items):
    for item in items:
        if SIM_FIXTURES & set(getattr(item, "fixturenames", ())) and not item.get_closest_marker("sim"):
            item.add_marker(pytest.mark.sim)


@pytest.fixture(scope="session")
def push_demos(tmp_path_factory):
    """Two PushCube-v1 demos (seeds 0, 1), collected uninterrupted."""
    from roboflow4d.data.collect import collect

    out = tmp_path_factory.mktemp("push_demos")
    report = collect(CollectConfig(env_id="PushCube-v1", num_demos=2, seed=0), out, progress=False)
    assert report.kept == [0, 1], report.summary()
    return out


@pytest.fixture(scope="session")
def pick_demos(tmp_path_factory):
    """One PickCube-v1 demo: reach, then grasp and carry."""
    from roboflow4d.data.collect import collect

    out = tmp_path_factory.mktemp("pick_demos")
    report = collect(CollectConfig(env_id="PickCube-v1", num_demos=1, seed=0), out, progress=False)
    assert len(report.kept) == 1, report.summary()
    return out


@pytest.fixture(scope="session")
def push_flows(push_demos, tmp_path_factory):
    from roboflow4d.config import FlowConfig
    from roboflow4d.data.flows import make_flows

    out = tmp_path_factory.mktemp("flows") / "push.h5"
    make_flows([push_demos], out, FlowConfig(val_fraction=0.5), progress=False)
    return out


@pytest.fixture
def rng():
    return np.random.default_rng(0)
