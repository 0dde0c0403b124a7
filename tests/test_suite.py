"""eval-suite without the simulator: per-task folders from the {task} pattern, the table, the suite mean."""

from types import SimpleNamespace

import pytest

from roboflow4d.errors import RoboFlow4DError
from roboflow4d.evaluate import suite


def test_the_suite_table_has_a_row_per_task_and_the_mean_success(monkeypatch, tmp_path):
    import roboflow4d.envs.libero as libero

    calls = []

    def fake_eval(env_id, policy, planner, *, episodes, seed, loop, out, compile):
        calls.append((env_id, policy, planner, episodes, seed, out.name))
        wins = {"libero_object/0": 3, "libero_object/2": 1}[env_id]
        return {"successes": wins, "episodes": episodes, "steps_to_success_mean": 100.0 if wins else None}

    monkeypatch.setattr(suite, "evaluate_closed_loop", fake_eval)
    monkeypatch.setattr(libero, "get_task", lambda env_id: SimpleNamespace(instruction=f"do {env_id}"))
    table = suite.evaluate_suite("libero_object", "runs/lo{task}/dp", "runs/lo{task}/world", tasks=[0, 2],
                                 episodes=4, loop_for=lambda env: None, out_dir=tmp_path)
    assert calls == [("libero_object/0", "runs/lo0/dp", "runs/lo0/world", 4, 0, "task_0.json"),
                     ("libero_object/2", "runs/lo2/dp", "runs/lo2/world", 4, 0, "task_2.json")]
    assert "| 0 | do libero_object/0 | 3/4 = 75% |" in table
    assert "| 2 | do libero_object/2 | 1/4 = 25% |" in table
    assert "**4/8 = 50.0%**" in table
    assert (tmp_path / "suite.md").read_text() == table


def test_an_unknown_suite_is_refused_with_the_list():
    with pytest.raises(RoboFlow4DError, match="libero_spatial, libero_object"):
        suite.evaluate_suite("libero_100", "p", None, tasks=[0], episodes=1, loop_for=lambda e: None,
                             out_dir="unused")
