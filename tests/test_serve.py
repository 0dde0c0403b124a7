"""``roboflow4d serve`` and its client: remote plans equal in-process ones, and bad input, bad tokens and bad
clients are refused without hurting the clients that behave."""

from __future__ import annotations

import socket
import threading
import time

import msgpack
import numpy as np
import pytest
import torch
from tiny import TINY

from roboflow4d.demo import shipped_pair
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.model.plan_request import LocalPlanner, PlanRequest
from roboflow4d.model.roboflow4d import RoboFlow4D
from roboflow4d.serve import protocol, read_token
from roboflow4d.serve.client import PlannerClient, PlannerServiceError
from roboflow4d.serve.server import BackgroundServer, PlanService, check_binding

TOKEN = "a-test-token-of-some-length"


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return RoboFlow4D(TINY).eval()


def _service(model, **kwargs):
    return PlanService(model, "tiny-0", **kwargs)


def _request(seed=0, points=True, size=48, **changes) -> PlanRequest:
    rng = np.random.default_rng(seed)
    request = PlanRequest(rng.integers(0, 256, (TINY.history, size, size, 3), dtype=np.uint8),
                          "push the cube to the goal region",
                          rng.uniform(0, size, (TINY.num_points, 2)).astype(np.float32) if points else None,
                          seed=seed)
    for key, value in changes.items():
        setattr(request, key, value)
    return request


def _raw(url, message) -> dict:
    """One message sent as is (bytes, or a dict to encode) on a connection of its own; the reply."""
    from websockets.sync.client import connect

    with connect(url, max_size=None, proxy=None) as ws:
        ws.send(message if isinstance(message, (bytes, str)) else protocol.encode(message))
        return protocol.decode(ws.recv(timeout=30))


def test_a_remote_plan_equals_the_in_process_plan_of_the_same_request(model):
    local = LocalPlanner(model)
    with BackgroundServer(_service(model)) as server:
        client = PlannerClient(server.url)
        for seed, points in ((0, True), (1, False), (2, True)):
            remote = client.plan(_request(seed, points))
            np.testing.assert_array_equal(remote, local.plan(_request(seed, points)))
        assert remote.shape == (1, TINY.num_points, TINY.num_keyframes, 3) and remote.dtype == np.float32
        several = client.plan(_request(3, num_samples=3))
        assert several.shape[0] == 3 and not np.allclose(several[0], several[1])  # samples, not copies
        health, spec = client.health(), client.spec
        client.close()
    assert health["model_id"] == "tiny-0" and health["history"] == TINY.history
    assert health["num_points"] == TINY.num_points and health["served"] == 4
    assert spec.num_keyframes == TINY.num_keyframes


def test_the_loop_planner_plans_the_same_through_the_service(model):
    from roboflow4d.loop.adapters import WorldModelPlanner

    rng = np.random.default_rng(0)
    history = [{"rgb": rng.integers(0, 256, (48, 48, 3), dtype=np.uint8)} for _ in range(3)]
    with BackgroundServer(_service(model)) as server:
        planners = [WorldModelPlanner(backend, "push the cube", np.array([1]))
                    for backend in (model, PlannerClient(server.url))]
        plans = []
        for planner in planners:
            planner.query_points = lambda frame: None
            planner.reseed(7)
            plans.append([planner.plan(history[: i + 1]) for i in range(3)])
            planner.close()
    np.testing.assert_array_equal(np.stack(plans[0]), np.stack(plans[1]))
    assert not np.array_equal(plans[0][1], plans[0][2])  # each plan has noise of its own


def test_a_token_is_required_once_set_and_beyond_loopback(model, tmp_path):
    with pytest.raises(RoboFlow4DError, match="--host 0.0.0.0 listens beyond this machine: give --token-file"):
        check_binding("0.0.0.0", None)
    check_binding("0.0.0.0", TOKEN)
    check_binding("::1", None)
    short = tmp_path / "short"
    short.write_text("abc\n")
    with pytest.raises(RoboFlow4DError, match="has 3 characters; use at least 16"):
        read_token(short)
    with BackgroundServer(_service(model, token=TOKEN)) as server:
        for token in (None, "wrong-token-of-some-length"):
            client = PlannerClient(server.url, token=token)
            with pytest.raises(PlannerServiceError, match="refused the connection \\(401\\): missing or wrong token"):
                client.plan(_request())
            with pytest.raises(PlannerServiceError, match="answered 401"):
                client.health()
        good = PlannerClient(server.url, token=TOKEN)
        assert good.plan(_request()).shape[0] == 1
        good.close()


@pytest.mark.parametrize(("change", "error"), [
    ({"images": np.zeros((3, 48, 48, 3), np.uint8)}, "the model reads 2 frames"),
    ({"images": np.zeros((2, 48, 64, 3), np.uint8)}, "frames are 64x48: the model was trained on square"),
    ({"images": np.full((2, 48, 48, 3), np.nan, np.float32)}, "images hold NaN"),
    ({"images": np.full((2, 48, 48, 3), 2.0, np.float32)}, "float32 images must lie in \\[0, 1\\]"),
    ({"query_points": np.zeros((7, 2), np.float32)}, "the model plans for 6 query points, the request has 7"),
    ({"query_points": np.full((6, 2), 60.0, np.float32)}, "query points must lie on the 48x48 frame"),
    ({"instruction": "  "}, "the instruction is empty"),
    ({"num_samples": 0}, "samples must be 1 to 64"),
])
def test_a_bad_request_is_refused_with_its_fix_and_the_connection_keeps_serving(model, change, error):
    with BackgroundServer(_service(model)) as server:
        client = PlannerClient(server.url)
        with pytest.raises(PlannerServiceError, match=error) as refused:
            client.plan(_request(**change))
        assert refused.value.status == 400
        assert client.plan(_request()).shape[0] == 1  # the same client, served again
        client.close()


def test_malformed_messages_get_an_error_reply(model):
    good = protocol.request_message(_request(), 5)
    truncated = protocol.encode(good)[:-100]
    lying = {**good, "images": {**good["images"], "shape": [2, 48, 48, 4]}}
    with BackgroundServer(_service(model)) as server:
        assert "not whole msgpack" in _raw(server.url, truncated)["error"]
        assert "send binary msgpack messages" in _raw(server.url, "a text message")["error"]
        reply = _raw(server.url, lying)
        assert reply["id"] == 5 and reply["status"] == 400
        assert "shape [2, 48, 48, 4] of uint8 is 18432 bytes, the data has 13824" in reply["error"]
        int16 = {**good, "images": {"dtype": "int16", "shape": [1], "data": b"xx"}}
        assert "images: dtype 'int16' is not one of uint8, float32" in _raw(server.url, int16)["error"]
        assert "unknown request keys pickle" in _raw(server.url, {**good, "pickle": b"x"})["error"]
        assert "unknown request type 'run'" in _raw(server.url, {**good, "type": "run"})["error"]
        assert _raw(server.url, good)["ok"]


def test_an_oversized_request_closes_only_its_own_connection(model):
    with BackgroundServer(_service(model, max_request_bytes=20_000)) as server:
        client = PlannerClient(server.url)
        with pytest.raises(PlannerServiceError, match="larger than the planner accepts \\(20000 bytes\\)"):
            client.plan(_request(size=64))
        assert client.plan(_request(size=32)).shape[0] == 1  # reconnected; small frames still fit
        client.close()


def test_slow_and_vanishing_clients_do_not_hold_up_the_others(model):
    with BackgroundServer(_service(model)) as server:
        slow = socket.create_connection(("127.0.0.1", server.port))
        slow.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n")  # a handshake that never ends
        from websockets.sync.client import connect

        vanishing = connect(server.url, max_size=None, proxy=None, legacy=True)
        vanishing.send(protocol.encode(protocol.request_message(_request(), 1)))
        vanishing.close()  # gone before its reply
        client = PlannerClient(server.url)
        start = time.perf_counter()
        plan = client.plan(_request())
        assert time.perf_counter() - start < 5 and plan.shape[0] == 1
        slow.close()
        client.close()


def test_concurrent_clients_each_get_their_own_plans(model):
    local = LocalPlanner(model)
    expected = {seed: local.plan(_request(seed)) for seed in range(8)}
    got, errors = {}, []
    with BackgroundServer(_service(model)) as server:
        def work(seeds):
            client = PlannerClient(server.url)
            try:
                for seed in seeds:
                    got[seed] = client.plan(_request(seed))
            except Exception as err:
                errors.append(err)
            client.close()

        threads = [threading.Thread(target=work, args=(range(i, 8, 4),)) for i in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    assert not errors and sorted(got) == list(range(8))
    for seed in range(8):
        np.testing.assert_array_equal(got[seed], expected[seed])


def test_no_server_and_a_bad_url_are_one_line_errors():
    with pytest.raises(RoboFlow4DError, match="a planner URL starts with ws:// or wss://"):
        PlannerClient("http://127.0.0.1:1/")
    free = socket.socket()
    free.bind(("127.0.0.1", 0))
    port = free.getsockname()[1]
    free.close()
    client = PlannerClient(f"ws://127.0.0.1:{port}", timeout=2)
    with pytest.raises(PlannerServiceError, match="cannot reach the planner at .* is `roboflow4d serve` running"):
        client.plan(_request())
    with pytest.raises(PlannerServiceError, match="cannot reach the planner"):
        client.health()


def test_arrays_travel_as_raw_little_endian_bytes():
    array = np.arange(6, dtype=np.float32).reshape(2, 3)
    packed = protocol.pack_array(array)
    assert packed == {"dtype": "float32", "shape": [2, 3], "data": array.astype("<f4").tobytes()}
    np.testing.assert_array_equal(protocol.unpack_array(msgpack.unpackb(msgpack.packb(packed)), "a"), array)
    with pytest.raises(ValueError, match="only uint8, float32 arrays travel"):
        protocol.pack_array(np.zeros(2, np.float64))


def test_plan_through_a_served_model_equals_plan_in_process(model, tmp_path):
    from PIL import Image

    from roboflow4d.cli import main
    from roboflow4d.model.planning import plan_from_files

    model.save_pretrained(tmp_path / "m")
    rng = np.random.default_rng(0)
    for name in ("f0", "f1"):
        Image.fromarray(rng.integers(0, 256, (40, 40, 3), dtype=np.uint8)).save(tmp_path / f"{name}.png")
    (tmp_path / "points.json").write_text(str(rng.uniform(0, 40, (TINY.num_points, 2)).tolist()))
    kwargs = {"history": [tmp_path / "f0.png"], "points": tmp_path / "points.json", "seed": 3, "num_samples": 2}
    local = plan_from_files(tmp_path / "m", tmp_path / "f1.png", "push the cube", **kwargs)
    served = RoboFlow4D.from_pretrained(tmp_path / "m").eval()
    with BackgroundServer(_service(served)) as server:
        remote = plan_from_files(server.url, tmp_path / "f1.png", "push the cube", **kwargs)
        with pytest.raises(RoboFlow4DError, match="a served model takes none of them"):
            plan_from_files(server.url, tmp_path / "f1.png", "push", goal=[0, 0, 0])
        code = main(["plan", "--planner", server.url, "--image", str(tmp_path / "f1.png"), "--instruction", "push",
                     "--out", str(tmp_path / "plan.json")])
    assert remote["flow"] == local["flow"] and remote["shape"] == [2, TINY.num_points, TINY.num_keyframes, 3]
    assert code == 0 and remote["planner"] == server.url


def test_serve_refuses_a_public_address_without_a_token_and_a_missing_model(tmp_path, capsys):
    from roboflow4d.cli import main

    assert main(["serve", "--model", str(tmp_path / "none"), "--host", "0.0.0.0"]) == 2
    assert "--host 0.0.0.0 listens beyond this machine: give --token-file" in capsys.readouterr().err
    assert main(["serve", "--model", str(tmp_path / "none")]) == 2
    assert "none" in capsys.readouterr().err


def test_a_service_started_to_snap_ends_every_plan_at_the_goal_the_model_reads_and_says_so():
    from tiny import READER_TINY, model_with_camera

    from roboflow4d.serve.server import serve_model

    goal_model = model_with_camera(READER_TINY).eval()
    request = _request(size=48)
    request.images = request.images[:READER_TINY.history]
    request.query_points = request.query_points[:READER_TINY.num_points]
    service = PlanService(goal_model, "goal-0", snap=True)
    assert service.spec.model_id == "goal-0+snap"  # eval results of snapped and plain plans never mix
    plans, _ = service.plan(request)
    images = torch.from_numpy(request.images).permute(0, 3, 1, 2)[None].float() / 255.0
    read = goal_model.read_goal(images, [request.instruction], torch.from_numpy(request.query_points)[None])[0]
    np.testing.assert_allclose(plans[0, :, -1].mean(0), read.numpy(), atol=1e-5)
    with pytest.raises(RoboFlow4DError, match="--snap-goal ends plans at the goal a model reads: .* reads none"):
        serve_model(str(shipped_pair("PushCube-v1")[0]), "127.0.0.1", 0, snap=True)
