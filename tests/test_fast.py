"""The fast inference path: cached text features and compiled, weight-frozen graphs give the eager results."""

from __future__ import annotations

import torch
from tiny import TINY, TINY_POLICY, policy_obs, policy_plan, tiny_batch

from roboflow4d.model.fast import optimise_for_acting, optimise_for_planning
from roboflow4d.model.roboflow4d import RoboFlow4D
from roboflow4d.policy.policy import FlowPolicy


def _model(seed: int = 0) -> RoboFlow4D:
    torch.manual_seed(seed)
    model = RoboFlow4D(TINY)
    for p in model.parameters():  # adaLN-Zero starts at the identity: perturb so outputs depend on everything
        p.data.add_(torch.randn(p.shape) * 0.05)
    return model.eval()


def _plan_of(model: RoboFlow4D, batch: dict) -> torch.Tensor:
    return model.plan(batch["images"], batch["instruction"], batch["query_uv"], num_samples=2,
                      generator=torch.Generator().manual_seed(3))


def _graphs_compiled(call) -> int:
    """How many graphs torch.compile made during ``call()`` (0: everything ran eagerly)."""
    from torch._dynamo.utils import counters

    torch._dynamo.reset()
    counters.clear()
    call()
    return counters["stats"]["unique_graphs"]


def test_text_cache_runs_the_text_tower_once_per_instruction_and_changes_nothing(monkeypatch):
    model, batch = _model(), tiny_batch(b=3)
    batch["instruction"] = ["push the cube", "pick the cube", "push the cube"]
    expected = _plan_of(model, batch)
    calls = []
    original = model.observation.encode_text
    monkeypatch.setattr(model.observation, "encode_text", lambda texts, device: calls.append(list(texts))
                        or original(texts, device))
    model.cache_text(True)
    first, second = _plan_of(model, batch), _plan_of(model, batch)
    assert calls == [["pick the cube", "push the cube"]]  # each distinct text once, then never again
    torch.testing.assert_close(first, expected, rtol=0, atol=1e-6)
    torch.testing.assert_close(second, expected, rtol=0, atol=1e-6)
    model.train()
    model.encode(batch["images"], batch["instruction"], batch["query_uv"])  # training never reads the cache
    assert len(calls) == 2
    model.cache_text(False)
    assert model._text_cache is None


def test_compiled_planner_matches_eager_and_saves_the_same_weights(tmp_path):
    model, batch = _model(), tiny_batch(b=1)
    expected = _plan_of(model, batch)
    keys = list(model.state_dict())
    optimise_for_planning(model)
    compiled = _graphs_compiled(lambda: _plan_of(model, batch))
    assert compiled == 2  # the visual encoder and the FlowDiT, each one graph: no break, no eager fallback
    torch.testing.assert_close(_plan_of(model, batch), expected, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(_plan_of(model, batch), expected, rtol=1e-4, atol=1e-5)  # the replayed graph
    assert list(model.state_dict()) == keys and not any(p.requires_grad for p in model.parameters())
    model.save_pretrained(tmp_path / "m")
    torch.testing.assert_close(_plan_of(RoboFlow4D.from_pretrained(tmp_path / "m"), batch), expected,
                               rtol=1e-4, atol=1e-5)


def test_compiled_policy_matches_eager():
    torch.manual_seed(0)
    policy = FlowPolicy(TINY_POLICY.replace(denoiser="dp", use_flow=True)).eval()
    obs, plan = policy_obs(b=1), policy_plan(b=1)

    def act():
        return policy.act(obs, plan, generator=torch.Generator().manual_seed(5))

    expected = act()
    optimise_for_acting(policy)
    assert _graphs_compiled(act) == 3  # the image encoder, the flow encoder and the denoiser
    torch.testing.assert_close(act(), expected, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(act(), expected, rtol=1e-4, atol=1e-5)
