"""The planner service under load: 1, 4 and 16 concurrent clients on loopback, each for a fixed time.

usage: python benchmarks/serve_load.py [--model checkpoints/pushcube-push] [--clients 1 4 16] [--seconds 60]
                                       [--out FILE.json]

Every reply is checked against the in-process plan of the same request and seed (computed first, in this
process), so a lost, duplicated or mismatched reply fails the run. Rows: requests answered, plans per second,
p50 / p99 latency as the client sees it, and the service's overhead: the one-client p50 against the
in-process plan's median on the same requests. Each client sends its next request when its reply is in (a
robot waits for its plan); the server plans one request at a time, so with more clients the latency grows
by the queue and the throughput stays the model's. Run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import threading
import time
from pathlib import Path

import numpy as np
import torch

from roboflow4d.fileio import file_digest, provenance, write_json
from roboflow4d.model.plan_request import LocalPlanner, PlanRequest
from roboflow4d.model.roboflow4d import RoboFlow4D
from roboflow4d.serve.client import PlannerClient
from roboflow4d.serve.server import BackgroundServer, PlanService

DISTINCT_REQUESTS = 16


def requests_for(spec, image_side: int = 128) -> list[PlanRequest]:
    """Distinct requests the size of a ManiSkill observation (the model's history of 128 x 128 frames)."""
    out = []
    for seed in range(DISTINCT_REQUESTS):
        rng = np.random.default_rng(seed)
        out.append(PlanRequest(rng.integers(0, 256, (spec.history, image_side, image_side, 3), dtype=np.uint8),
                               "push the cube to the goal region",
                               rng.uniform(0, image_side, (spec.num_points, 2)).astype(np.float32), seed=seed))
    return out


def quantile(values: list[float], q: float) -> float:
    return float(np.quantile(np.asarray(values), q)) if values else float("nan")


def load(url: str, clients: int, seconds: float, requests: list[PlanRequest], expected: list[np.ndarray]) -> dict:
    latencies: list[float] = []
    problems: list[str] = []
    lock = threading.Lock()
    deadline = time.perf_counter() + seconds

    def client(index: int) -> None:
        connection = PlannerClient(url, timeout=120)
        i = index
        try:
            while time.perf_counter() < deadline:
                k = i % len(requests)
                start = time.perf_counter()
                plans = connection.plan(requests[k])
                took = time.perf_counter() - start
                with lock:
                    latencies.append(took)
                    if plans.shape != expected[k].shape or not np.allclose(plans, expected[k], atol=1e-6):
                        problems.append(f"client {index} request {k}: a reply other than its in-process plan")
                i += clients
        except Exception as err:  # counted: the run then fails
            with lock:
                problems.append(f"client {index}: {type(err).__name__}: {err}")
        finally:
            connection.close()

    start = time.perf_counter()
    threads = [threading.Thread(target=client, args=(i,)) for i in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - start
    return {"clients": clients, "seconds": wall, "answered": len(latencies), "plans_per_s": len(latencies) / wall,
            "p50_ms": quantile(latencies, 0.5) * 1e3, "p99_ms": quantile(latencies, 0.99) * 1e3,
            "problems": problems}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=Path("checkpoints/pushcube-push"))
    parser.add_argument("--clients", type=int, nargs="+", default=[1, 4, 16])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads of the server")
    parser.add_argument("--out", type=Path, default=Path("outputs/bench/serve_load.json"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    model = RoboFlow4D.from_pretrained(args.model).eval()
    local = LocalPlanner(model)
    requests = requests_for(local.spec)
    local.plan(requests[0])  # warm-up
    in_process, expected = [], []
    for request in requests:
        start = time.perf_counter()
        expected.append(local.plan(request))
        in_process.append(time.perf_counter() - start)
    service = PlanService(model, file_digest(args.model / "model.safetensors"))
    rows = []
    with BackgroundServer(service) as server:
        for clients in args.clients:
            rows.append(load(server.url, clients, args.seconds, requests, expected))
    in_process_ms = statistics.median(in_process) * 1e3
    print(f"planner service, {args.model} ({service.spec.model_id}); in-process plan median {in_process_ms:.1f} ms")
    print(f"{'clients':>7} {'answered':>8} {'plans/s':>8} {'p50 ms':>8} {'p99 ms':>8}  problems")
    for row in rows:
        print(f"{row['clients']:>7} {row['answered']:>8} {row['plans_per_s']:>8.1f} {row['p50_ms']:>8.1f} "
              f"{row['p99_ms']:>8.1f}  {len(row['problems'])}")
    one = next((r for r in rows if r["clients"] == 1), None)
    overhead = None if one is None else one["p50_ms"] - in_process_ms
    if overhead is not None:
        print(f"service overhead at one client: {overhead:+.1f} ms per plan (p50 against the in-process median)")
    write_json(args.out, {"model": str(args.model), "model_id": service.spec.model_id, "threads": args.threads,
                          "seconds_per_row": args.seconds, "distinct_requests": DISTINCT_REQUESTS,
                          "in_process_median_ms": in_process_ms, "overhead_ms": overhead, "rows": rows,
                          **provenance(["python", *sys.argv])})
    print(f"saved {args.out}")
    if any(row["problems"] for row in rows):
        raise SystemExit("replies lost, failed or mismatched: " + "; ".join(p for r in rows for p in r["problems"][:3]))


if __name__ == "__main__":
    main()
