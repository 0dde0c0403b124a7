"""How fast is a flow plan, a policy chunk and one closed-loop step? A printed table, also written as JSON.

usage: python benchmarks/plan_latency.py [--presets cpu-tiny paper] [--device cpu|cuda] [--out FILE.json]
                                         [--model DIR --flows FILE.h5]   # accuracy beside speed

Rows, per preset, all at batch 1 on the same machine in the same run:
- ``this model, the release's loop``: this project's model run as the official release runs its inference:
  the encoders re-run inside every one of 20 DDIM steps (both guidance passes batched, as the release does);
- ``encode once``: the observation encoded once per plan, then only the FlowDiT per step;
- ``+ batched CFG``: kept for the per-step split (the same batching as above);
- fewer steps with DDIM and DPM-Solver++; the fast path of ``roboflow4d.model.fast`` (text features cached,
  encoder and FlowDiT compiled with frozen weights); bf16 autocast on CUDA.
Each row: median and p95 latency over warm runs, the split into encoding and denoising, FLOPs per plan
(the formulas of ``torch.utils.flop_counter``) and the floor that the device's measured matmul rate implies. With
``--model/--flows`` each sampler row also gets ``horizon_l2`` against the reference sampler (100 DDIM steps)
on the same validation samples, so no speed-up hides an accuracy loss. Then scaling with steps, N, K,
history and batch; the policies per action chunk (eager, and compiled with fewer steps); and one full
closed-loop control step with the shipped checkpoints. Run it on a quiet machine: other load makes every row slower.

The ``shipped`` section times the shipped PushCube checkpoints themselves, each speed-up its own row (the
release's loop -> encode once -> the model's own step count -> compiled), the policy's chunk in the same run, and,
given ``--flows``, the compiled path's accuracy measured directly against the eager path on the same samples.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import flop_registry

from roboflow4d.demo import shipped_pair
from roboflow4d.model import diffusion
from roboflow4d.model.config import preset
from roboflow4d.model.fast import optimise_for_acting, optimise_for_planning
from roboflow4d.model.roboflow4d import RoboFlow4D


def timing_preset(name: str):
    """A preset with every timestep trained, so that any step count may be timed (speed does not depend on
    which timesteps a model was trained on; ``cpu-tiny`` trains on the high-noise end only)."""
    config = preset(name)
    return config.replace(diffusion=dataclasses.replace(config.diffusion, train_t_min=0.0))


def timed(fn, repeats: int, warmup: int = 2) -> dict:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        start = time.perf_counter()
        fn()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    return {"median_ms": statistics.median(times) * 1e3, "p95_ms": float(np.percentile(times, 95)) * 1e3}


class _FlopCount(TorchDispatchMode):
    """Sums ``torch.utils.flop_counter``'s per-op formulas (matmuls, convolutions, attention). Unlike
    ``FlopCounterMode`` it tracks no modules, so it also counts inside ``torch.inference_mode``."""

    def __init__(self):
        super().__init__()
        self.total = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        packet = func._overloadpacket
        if packet not in flop_registry:  # composite ops (matmul, linear): count what they decompose into
            with self:
                out = func.decompose(*args, **kwargs)
            if out is not NotImplemented:
                return out
        out = func(*args, **kwargs)
        if packet in flop_registry:
            self.total += flop_registry[packet](*args, **kwargs, out_val=out)
        return out


def flops(fn) -> float:
    with _FlopCount() as counter:
        fn()
    return float(counter.total)


def matmul_rate(device: str) -> float:
    """Measured FLOP/s of a large float32 matmul on this device (the peak a plan could hope for)."""
    a = torch.randn(1024, 1024, device=device)
    rate = timed(lambda: a @ a, repeats=10)
    return 2 * 1024**3 / (rate["median_ms"] / 1e3)


def inputs(model: RoboFlow4D, batch: int, device: str, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    c = model.config
    images = torch.rand(batch, c.history, 3, 128, 128, generator=g).to(device)
    uv = (torch.rand(batch, c.num_points, 2, generator=g) * 128).to(device)
    return images, ["push the cube to the goal region"] * batch, uv


@torch.inference_mode()
def naive_plan(model: RoboFlow4D, images, instructions, uv, steps: int, cfg_scale: float, generator=None):
    """This model run as the release runs inference: the encoders inside every step (the guidance passes
    batched, as the release batches them)."""
    c = model.config
    shape = (images.shape[0], c.num_points, c.num_keyframes, 3)

    def denoise(x_t, t):
        cond = model.encode(images, instructions, uv)
        if cfg_scale == 0:
            return model.velocity(x_t, t, cond)
        v = model.velocity(torch.cat([x_t, x_t]), torch.cat([t, t]), cond.cat(model.null_condition(cond)))
        return diffusion.guided(*v.chunk(2), cfg_scale)

    return diffusion.sample(denoise, shape, diffusion.sampling_scheduler(c.diffusion), steps,
                            generator=generator, device=images.device)


@torch.inference_mode()
def encode_once_sequential(model, images, instructions, uv, steps, cfg_scale, generator=None):
    c = model.config
    cond = model.encode(images, instructions, uv)
    null = model.null_condition(cond)
    shape = (images.shape[0], c.num_points, c.num_keyframes, 3)

    def denoise(x_t, t):
        v_c = model.velocity(x_t, t, cond)
        return v_c if cfg_scale == 0 else diffusion.guided(v_c, model.velocity(x_t, t, null), cfg_scale)

    return diffusion.sample(denoise, shape, model._sampler, steps, generator=generator, device=images.device)


def with_sampler(model: RoboFlow4D, sampler: str) -> RoboFlow4D:
    cfg = model.config.diffusion
    model._sampler = diffusion.sampling_scheduler(cfg.__class__(**{**cfg.__dict__, "sampler": sampler}))
    return model


def plan_rows(name: str, device: str, repeats: int, cfg_scale: float, compiled: bool,
              max_steps: int = 100) -> list[dict]:
    torch.manual_seed(0)
    model = RoboFlow4D(timing_preset(name)).to(device).eval()
    images, texts, uv = inputs(model, 1, device)
    params = sum(p.numel() for p in model.parameters())
    with torch.inference_mode():
        encode = timed(lambda: model.encode(images, texts, uv), repeats)
    variants = [
        ("this model, the release's loop", lambda: naive_plan(model, images, texts, uv, 20, cfg_scale), 20),
        ("encode once", lambda: encode_once_sequential(model, images, texts, uv, 20, cfg_scale), 20),
        ("+ batched CFG", lambda: model.plan(images, texts, uv, steps=20, cfg_scale=cfg_scale), 20),
        ("+ DDIM 10 steps", lambda: model.plan(images, texts, uv, steps=10, cfg_scale=cfg_scale), 10),
        ("+ DDIM 5 steps", lambda: model.plan(images, texts, uv, steps=5, cfg_scale=cfg_scale), 5),
        ("+ DDIM 1 step", lambda: model.plan(images, texts, uv, steps=1, cfg_scale=cfg_scale), 1),
    ]
    rows = []
    for label, fn, steps in variants:
        if steps > max_steps:  # a big preset on a CPU: 20 steps of the paper's FlowDiT take minutes
            continue
        row = {"preset": name, "variant": label, "steps": steps, "cfg_scale": cfg_scale, "parameters": params,
               **timed(fn, repeats), "flops": flops(fn)}
        row["encode_ms"] = encode["median_ms"] * (steps if label.startswith("this model") else 1)
        row["denoise_ms"] = row["median_ms"] - row["encode_ms"]
        rows.append(row)
    if max_steps >= 5:
        dpm = with_sampler(model, "dpm")
        fn = lambda: dpm.plan(images, texts, uv, steps=5, cfg_scale=cfg_scale)  # noqa: E731
        rows.append({"preset": name, "variant": "+ DPM-Solver++ 5 steps", "steps": 5, "cfg_scale": cfg_scale,
                     "parameters": params, **timed(fn, repeats), "flops": flops(fn),
                     "encode_ms": encode["median_ms"]})
        with_sampler(model, model.config.diffusion.sampler)
    plan_flops = {r["steps"]: r["flops"] for r in rows
                  if not r["variant"].startswith(("this model", "encode once"))}
    fast_steps = [steps for steps in (1, 10) if steps <= max_steps]
    if device == "cuda":
        steps = fast_steps[-1]

        def bf16():
            with torch.autocast("cuda", dtype=torch.bfloat16):
                return model.plan(images, texts, uv, steps=steps, cfg_scale=cfg_scale)
        rows.append({"preset": name, "variant": f"+ bf16 autocast, DDIM {steps}", "steps": steps,
                     "cfg_scale": cfg_scale, "parameters": params, **timed(bf16, repeats),
                     "flops": plan_flops.get(steps), "encode_ms": encode["median_ms"]})
    if compiled:
        optimise_for_planning(model)  # the fast path: text features cached, encoder and FlowDiT compiled
        for steps in fast_steps:
            fn = lambda steps=steps: model.plan(images, texts, uv, steps=steps, cfg_scale=cfg_scale)  # noqa: E731
            rows.append({"preset": name, "variant": f"+ compiled, text cached, DDIM {steps}", "steps": steps,
                         "cfg_scale": cfg_scale, "parameters": params, **timed(fn, repeats, warmup=3),
                         "flops": plan_flops.get(steps), "encode_ms": None})
    return rows


def accuracy_rows(model_dir: str, flow_file: str, samples: int) -> list[dict]:
    """horizon_l2 of each sampler setting against the reference sampler (DDIM 100) on the same samples. A model
    trained on the high-noise timesteps only (``train_t_min`` > 0, as the shipped one) refuses every step
    count that reaches below them: then only its own one-step sampler, against the truth alone."""
    from torch.utils.data import DataLoader

    from roboflow4d.data.dataset import FlowDataset, collate_samples
    from roboflow4d.evaluate.flow_metrics import flow_errors

    model = RoboFlow4D.from_pretrained(model_dir)
    batch = next(iter(DataLoader(FlowDataset(flow_file, "val"), batch_size=samples, collate_fn=collate_samples)))
    args = (batch["images"], batch["instruction"], batch["query_uv"])

    def plan(sampler, steps):
        with_sampler(model, sampler)
        return model.plan(*args, steps=steps, generator=torch.Generator().manual_seed(0))[:, 0]

    settings = [("ddim", 100), ("ddim", 20), ("ddim", 10), ("ddim", 5), ("ddim", 2), ("ddim", 1), ("dpm", 10),
                ("dpm", 5)]
    if model.config.diffusion.train_t_min > 0:
        settings = [(model.config.diffusion.sampler, model.config.diffusion.sample_steps)]
    reference = None if len(settings) == 1 else plan("ddim", 100)
    rows = []
    for sampler, steps in settings:
        pred = plan(sampler, steps)
        rows.append({"sampler": sampler, "steps": steps, "cfg_scale": model.config.diffusion.cfg_scale,
                     "horizon_l2": flow_errors(pred, batch["flow"])["horizon_l2"].mean().item(),
                     "vs_reference": None if reference is None else
                     flow_errors(pred, reference)["horizon_l2"].mean().item()})
    with_sampler(model, model.config.diffusion.sampler)
    return rows


def shipped_rows(model_dir: str, policy_dir: str, repeats: int, flow_file: str | None = None,
                 samples: int = 64, compiled: bool = True) -> dict:
    """The shipped checkpoints in one run: each speed-up of a plan as its own row, the policy's chunk eager and
    compiled, and (given ``flow_file``) the compiled plan's accuracy against the eager one on the same samples."""
    from roboflow4d.policy.policy import FlowPolicy

    model = RoboFlow4D.from_pretrained(model_dir)
    own = model.config.diffusion.sample_steps
    images, texts, uv = inputs(model, 1, "cpu")
    images = images[..., : model.config.image_size, : model.config.image_size]
    w = model.config.diffusion.cfg_scale
    rows = []

    def add(label, fn, steps, warmup=2):
        row = {"what": label, "steps": steps, **timed(fn, repeats, warmup=warmup)}
        if rows:
            row["speed_up_vs_previous"] = rows[-1]["median_ms"] / row["median_ms"]
        rows.append(row)

    # timing only: 20 steps reach timesteps the model was not trained on, so sample() is called directly
    add("this model, the release's loop (encoders in each step)", lambda: naive_plan(model, images, texts, uv, 20, w),
        20)
    add("encode once", lambda: encode_once_sequential(model, images, texts, uv, 20, w), 20)
    add(f"the model's own {own} step(s)", lambda: model.plan(images, texts, uv, steps=own), own)
    eager_ms = rows[-1]["median_ms"]
    if compiled:
        optimise_for_planning(model)
        add("compiled, text features cached", lambda: model.plan(images, texts, uv, steps=own), own, warmup=3)
    total = rows[0]["median_ms"] / rows[-1]["median_ms"]
    policy = FlowPolicy.from_pretrained(policy_dir)
    size, c = policy.config.image_size, policy.config
    obs = {"images": torch.rand(1, c.obs_horizon, 3, size, size), "state": torch.randn(1, c.obs_horizon, c.state_dim)}
    plan = torch.randn(1, c.num_points, c.num_keyframes, 3) * 0.05
    name = {"dp": "DP", "dit": "DiT"}.get(c.denoiser, c.denoiser)
    chunk = [{"what": f"{name} chunk, eager", "steps": c.diffusion.sample_steps,
              **timed(lambda: policy.act(obs, plan), repeats)}]
    if compiled:
        optimise_for_acting(policy)
        chunk.append({"what": f"{name} chunk, compiled", "steps": c.diffusion.sample_steps,
                      **timed(lambda: policy.act(obs, plan), repeats, warmup=3)})
    result = {"model": str(model_dir), "policy": str(policy_dir), "plan": rows, "release_loop_over_fast": total,
              "eager_plan_ms": eager_ms, "chunk": chunk}
    if flow_file and compiled:
        result["compiled_accuracy"] = compiled_accuracy(model_dir, flow_file, samples)
    return result


def compiled_accuracy(model_dir: str, flow_file: str, samples: int) -> dict:
    """horizon_l2 of the eager and the compiled plan of the same validation samples and noise, and how far
    the two plans are apart: the fast path's accuracy measured, not assumed."""
    from torch.utils.data import DataLoader

    from roboflow4d.data.dataset import FlowDataset, collate_samples
    from roboflow4d.evaluate.flow_metrics import check_flow_settings, flow_errors

    model = RoboFlow4D.from_pretrained(model_dir)
    dataset = FlowDataset(flow_file, "val")
    check_flow_settings(model, dataset, model_dir, flow_file)
    batch = next(iter(DataLoader(dataset, batch_size=samples, collate_fn=collate_samples)))
    args = (batch["images"], batch["instruction"], batch["query_uv"])
    eager = model.plan(*args, generator=torch.Generator().manual_seed(0))[:, 0]
    optimise_for_planning(model)
    compiled = model.plan(*args, generator=torch.Generator().manual_seed(0))[:, 0]
    return {"samples": int(len(eager)), "flows": str(flow_file),
            "eager_horizon_l2": flow_errors(eager, batch["flow"])["horizon_l2"].mean().item(),
            "compiled_horizon_l2": flow_errors(compiled, batch["flow"])["horizon_l2"].mean().item(),
            "max_abs_difference_m": (compiled - eager).abs().max().item()}


def scaling_rows(device: str, repeats: int) -> list[dict]:
    """cpu-tiny, DDIM 10, no guidance: latency as one size changes at a time."""
    base = timing_preset("cpu-tiny")
    rows = []
    grid = [("steps", [1, 5, 10, 20]), ("num_points", [16, 32, 64, 100]), ("num_keyframes", [5, 10, 20]),
            ("history", [1, 2, 4]), ("batch", [1, 4, 16])]
    for knob, values in grid:
        for value in values:
            config = base if knob in ("steps", "batch") else base.replace(**{knob: value})
            torch.manual_seed(0)
            model = RoboFlow4D(config).to(device).eval()
            images, texts, uv = inputs(model, value if knob == "batch" else 1, device)
            steps = value if knob == "steps" else 10
            t = timed(lambda: model.plan(images, texts, uv, steps=steps, cfg_scale=0.0), repeats)  # noqa: B023
            rows.append({"knob": knob, "value": value, **t})
    return rows


def policy_rows(device: str, repeats: int, compiled: bool, baseline_steps: int = 10,
                fast_steps: tuple[int, ...] = (1,)) -> list[dict]:
    """Each denoiser, with and without a plan, eager at Diffusion Policy's usual 10 DDIM steps and at the
    preset's own; the plan-conditioned ones also compiled (:func:`optimise_for_acting`) at the preset's
    steps and at ``fast_steps``. (Latency does not depend on the weights, so these are untrained.)"""
    from roboflow4d.policy.config import policy_preset
    from roboflow4d.policy.policy import FlowPolicy

    rows = []
    for denoiser in ("dp", "dit"):
        for use_flow in (False, True):
            torch.manual_seed(0)
            config = policy_preset("cpu-tiny").replace(denoiser=denoiser, use_flow=use_flow)
            policy = FlowPolicy(config).to(device).eval()
            size = config.image_size  # the loop's executor resizes the camera frames before the policy
            obs = {"images": torch.rand(1, config.obs_horizon, 3, size, size, device=device),
                   "state": torch.randn(1, config.obs_horizon, config.state_dim, device=device)}
            plan = torch.randn(1, config.num_points, config.num_keyframes, 3, device=device) if use_flow else None
            params = sum(p.numel() for p in policy.parameters())
            configured = config.diffusion.sample_steps
            settings = [("eager", steps) for steps in dict.fromkeys((baseline_steps, configured))]
            if compiled and use_flow:
                settings += [("compiled", steps) for steps in dict.fromkeys((configured, *fast_steps))]
            for i, (mode, steps) in enumerate(settings):
                if mode == "compiled" and settings[i - 1][0] == "eager":
                    optimise_for_acting(policy)

                def fn(policy=policy, obs=obs, plan=plan, steps=steps):
                    return policy.act(obs, plan, steps=steps)

                rows.append({"policy": denoiser, "flow": use_flow, "mode": mode, "steps": steps,
                             "parameters": params, **timed(fn, repeats, warmup=3 if mode == "compiled" else 2),
                             "flops": flops(fn) if mode == "eager" else None})
    return rows


def loop_rows(episodes: int, compiled: bool) -> list[dict]:
    """One full closed-loop control step on PushCube-v1 with the shipped checkpoints, run as ``demo`` runs them
    (the pair's own loop rule and step budget): simulation and rendering, the policy's chunks and the
    planner's plans together, per executed step (sync mode, 1 thread, as ``eval``)."""
    import tempfile

    from roboflow4d.demo import SHIPPED, shipped_pair
    from roboflow4d.evaluate.closed_loop import evaluate_closed_loop

    world_model, policy = shipped_pair("PushCube-v1")
    rows = []
    for mode in ("eager", "compiled") if compiled else ("eager",):
        with tempfile.TemporaryDirectory() as tmp:
            s = evaluate_closed_loop("PushCube-v1", policy, world_model, episodes=episodes, seed=1000,
                                     loop=SHIPPED["PushCube-v1"].loop, out=Path(tmp) / "r.json", progress=False,
                                     compile=mode == "compiled")
        rows.append({"mode": mode, "episodes": episodes, "control_step_ms": s["control_step_s"] * 1e3,
                     "planner_ms": s["planner_latency_s"]["median"] * 1e3,
                     "policy_chunk_ms": s["policy_latency_s"]["median"] * 1e3,
                     "plans_per_episode": s["planner_calls_per_episode"]})
    return rows


def table(rows: list[dict], columns: list[str]) -> str:
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.3g}" if abs(v) >= 1e4 else f"{v:.2f}" if abs(v) >= 10 else f"{v:.4g}"
        return str(v)
    lines = ["| " + " | ".join(columns) + " |", "|" + " --- |" * len(columns)]
    lines += ["| " + " | ".join(fmt(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["cpu-tiny", "paper"])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--repeats", type=int, default=20, help="timed runs per row (the paper preset: 3)")
    parser.add_argument("--cfg-scale", type=float, default=2.0, help="guidance weight of the plan rows")
    parser.add_argument("--no-compile", action="store_true",
                        help="skip the compiled rows (each compilation takes about a minute here)")
    parser.add_argument("--episodes", type=int, default=2, help="closed-loop episodes of the loop section")
    parser.add_argument("--max-steps", type=int, default=None,
                        help="skip plan rows with more denoising steps (default 100; the paper preset on a CPU: 1, "
                             "and no compiled rows there)")
    parser.add_argument("--model", default=None, help="a trained model folder, for the accuracy rows")
    parser.add_argument("--flows", default=None, help="its flow file (validation samples)")
    parser.add_argument("--samples", type=int, default=64)
    parser.add_argument("--sections", nargs="+", default=["shipped", "plans", "scaling", "policies", "loop"],
                        choices=["shipped", "plans", "scaling", "policies", "loop"], help="which tables to measure")
    parser.add_argument("--shipped", nargs=2, metavar=("MODEL", "POLICY"),
                        default=[str(p) for p in shipped_pair("PushCube-v1")],
                        help="the checkpoints of the shipped section (default: the shipped PushCube pair)")
    parser.add_argument("--out", type=Path, default=Path("outputs/bench/plan_latency.json"))
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    from roboflow4d.fileio import provenance

    started = time.perf_counter()
    report = {**provenance(["python", *sys.argv]), "device": args.device, "torch": torch.__version__,
              "threads": torch.get_num_threads(),
              "gpu": torch.cuda.get_device_name() if args.device == "cuda" else None,
              "matmul_flops_per_s": matmul_rate(args.device), "plans": []}
    if "shipped" in args.sections:
        report["shipped"] = shipped_rows(*args.shipped, args.repeats, args.flows, args.samples, not args.no_compile)
        print(table(report["shipped"]["plan"] + report["shipped"]["chunk"],
                    ["what", "steps", "median_ms", "p95_ms", "speed_up_vs_previous"]))
        print(f"the release's loop / the compiled path: {report['shipped']['release_loop_over_fast']:.1f}x; "
              f"compiled accuracy: {report['shipped'].get('compiled_accuracy')}")
    for name in args.presets if "plans" in args.sections else []:
        big_on_cpu = name == "paper" and args.device == "cpu"  # minutes per 20-step plan, and per compilation
        rows = plan_rows(name, args.device, args.repeats if name != "paper" else 3, args.cfg_scale,
                         not args.no_compile and not big_on_cpu, args.max_steps or (1 if big_on_cpu else 100))
        for row in rows:
            row["floor_ms"] = row["flops"] / report["matmul_flops_per_s"] * 1e3 if row["flops"] else None
        report["plans"] += rows
    print(f"device {args.device} ({report['gpu'] or report['machine']}), torch {report['torch']}, "
          f"{report['threads']} threads, matmul {report['matmul_flops_per_s'] / 1e9:.1f} GFLOP/s")
    if report["plans"]:
        print(table(report["plans"], ["preset", "variant", "steps", "median_ms", "p95_ms", "encode_ms",
                                      "flops", "floor_ms", "parameters"]))
    if args.model and args.flows:
        report["accuracy"] = accuracy_rows(args.model, args.flows, args.samples)
        print(table(report["accuracy"], ["sampler", "steps", "cfg_scale", "horizon_l2", "vs_reference"]))
    if "scaling" in args.sections:
        report["scaling"] = scaling_rows(args.device, max(args.repeats // 2, 3))
        print(table(report["scaling"], ["knob", "value", "median_ms", "p95_ms"]))
    if "policies" in args.sections:
        report["policies"] = policy_rows(args.device, args.repeats, not args.no_compile)
        print(table(report["policies"], ["policy", "flow", "mode", "steps", "median_ms", "p95_ms", "flops",
                                         "parameters"]))
    if "loop" in args.sections:
        report["loop"] = loop_rows(args.episodes, not args.no_compile)
        print(table(report["loop"], ["mode", "episodes", "control_step_ms", "planner_ms", "policy_chunk_ms",
                                     "plans_per_episode"]))
    report["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    report["wall_s"] = round(time.perf_counter() - started, 1)
    if args.device == "cuda":
        report["peak_cuda_mb"] = torch.cuda.max_memory_allocated() / 2**20
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))
    print(f"peak memory {report['peak_rss_mb']:.0f} MB (process RSS); written {args.out}")


if __name__ == "__main__":
    main()
