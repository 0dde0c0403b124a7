"""Commands that evaluate: eval-policy, eval (the closed loop), eval-suite, eval-flow."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from roboflow4d.cli.options import readout_argument


def _default_out(command: str, *names: str) -> Path:
    """Where an evaluation writes when no --out is given: outputs/, never the folder it reads."""
    return Path("outputs") / command / ("_".join(n.replace("/", "_") for n in names if n) + ".json")


def _digest(path: Path) -> str | None:
    """What names a file's content in an evaluation's inputs (None: no such file; the command says why)."""
    from roboflow4d.fileio import file_digest

    return file_digest(path) if path.is_file() else None


def _cmd_eval_policy(args: argparse.Namespace) -> None:
    from roboflow4d.fileio import provenance, refuse_other_inputs, write_json
    from roboflow4d.policy.train import evaluate_policy

    out = args.out or _default_out("eval-policy", Path(args.run).name)
    inputs = {"run": str(args.run), "max_samples": args.max_samples, "seed": args.seed, "steps": args.steps,
              "spacing": args.spacing, "weights": _digest(Path(args.run) / "model" / "policy.safetensors")}
    refuse_other_inputs(out, inputs, added=("weights",))
    result = evaluate_policy(args.run, max_samples=args.max_samples, seed=args.seed, steps=args.steps,
                             spacing=args.spacing)
    print(json.dumps(result, indent=2))
    write_json(out, {**result, "inputs": inputs, **provenance(args.argv)})
    print(f"saved {out}")


def _loop_config(args: argparse.Namespace, env_id: str):
    from roboflow4d.evaluate.closed_loop import default_max_steps
    from roboflow4d.loop.config import LoopConfig

    return LoopConfig(replan=args.replan, replan_every=args.replan_every, replan_unit=args.replan_unit,
                      max_steps_per_plan=args.max_steps_per_plan, gripper_debounce=args.gripper_debounce,
                      mode=args.mode, planner_timeout=args.planner_timeout, fallback=args.fallback,
                      plan_samples=args.plan_samples, max_plan_spread=args.max_plan_spread,
                      max_steps=args.max_steps or default_max_steps(env_id))


def _loop_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--max-steps", type=int, default=None,
                   help="the step budget of an episode (default 100; LIBERO: the suite's standard budget)")
    p.add_argument("--replan", default="atomic", choices=["atomic", "every"])
    p.add_argument("--replan-every", type=int, default=8,
                   help="r: executor steps (or chunks) per plan, for --replan every")
    p.add_argument("--replan-unit", default="step", choices=["step", "chunk"],
                   help="what --replan-every counts: control steps, or whole action chunks (a new plan drops the "
                        "rest of the current chunk, so 'chunk' never cuts one short)")
    p.add_argument("--max-steps-per-plan", type=int, default=40)
    p.add_argument("--gripper-debounce", type=int, default=1,
                   help="steps a new gripper command sign must hold before it ends the atomic task (1: at once)")
    p.add_argument("--mode", default="sync", choices=["sync", "async"])
    p.add_argument("--planner-timeout", type=float, default=10.0, help="seconds")
    p.add_argument("--fallback", default="last_plan", choices=["last_plan", "no_plan"])
    p.add_argument("--plan-samples", type=int, default=1)
    p.add_argument("--max-plan-spread", type=float, default=0.0, help="metres; 0 disables the check")


def _cmd_eval(args: argparse.Namespace) -> None:
    from roboflow4d.evaluate.closed_loop import default_seed, evaluate_closed_loop
    from roboflow4d.fileio import provenance

    out = args.out or Path("outputs/eval") / f"{args.env.replace('/', '_')}.json"
    seed = default_seed(args.env) if args.seed is None else args.seed
    evaluate_closed_loop(args.env, args.policy, args.planner, episodes=args.episodes, seed=seed,
                         loop=_loop_config(args, args.env), out=out, video_dir=args.video,
                         video_episodes=args.video_episodes, compile=args.compile, workers=args.workers,
                         sim_backend=args.sim_backend, readout=args.readout, plan_offset=args.plan_offset,
                         plan_offset_from=args.plan_offset_from,
                         plan_error=args.plan_error, planner_token_file=args.planner_token_file,
                         given_goal=args.given_goal, snap_goal=args.snap_goal, made_by=provenance(args.argv))
    print(Path(out).with_suffix(".md").read_text())
    print(f"results in {out}")


def _cmd_eval_suite(args: argparse.Namespace) -> None:
    from roboflow4d.evaluate.suite import evaluate_suite
    from roboflow4d.fileio import provenance

    table = evaluate_suite(args.suite, str(args.policy), None if args.planner is None else str(args.planner),
                           tasks=args.tasks, episodes=args.episodes, loop_for=lambda env: _loop_config(args, env),
                           out_dir=args.out, compile=args.compile, workers=args.workers,
                           made_by=provenance(args.argv))
    print(table)
    print(f"results in {args.out}/suite.json")


def _cmd_eval_flow(args: argparse.Namespace) -> None:
    from roboflow4d.evaluate.compatibility import model_folder
    from roboflow4d.evaluate.flow_metrics import evaluate_flow
    from roboflow4d.fileio import provenance, refuse_other_inputs, write_json

    model = Path(args.model)
    out = args.out or _default_out("eval-flow", model.parent.name if model.name == "model" else model.name,
                                   Path(args.flows).stem, args.split)
    inputs = {"model": str(args.model), "flows": str(args.flows), "split": args.split, "steps": args.steps,
              "seed": args.seed, "max_samples": args.max_samples, "readout": args.readout,
              "train_flows": None if args.train_flows is None else str(args.train_flows),
              "weights": _digest(model_folder(model, "config.json") / "model.safetensors"),
              "flows_sha256": _digest(Path(args.flows))}
    refuse_other_inputs(out, inputs, legacy=("model", "flows"), added=("weights", "flows_sha256"))
    result = evaluate_flow(args.model, args.flows, split=args.split, steps=args.steps, seed=args.seed,
                           max_samples=args.max_samples, readout=args.readout, train_flows=args.train_flows)
    print(json.dumps(result, indent=2))
    write_json(out, {**result, "model": str(args.model), "flows": str(args.flows), "inputs": inputs,
                     **provenance(args.argv)})
    print(f"saved {out}")


def add_commands(sub) -> None:
    """eval-policy, eval, eval-suite, eval-flow."""
    p = sub.add_parser("eval-policy", help="held-out action error of a train-policy run")
    p.add_argument("--run", required=True, type=Path, help="the --out folder of train-policy")
    p.add_argument("--max-samples", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=None, help="DDIM steps (default: the policy's own)")
    p.add_argument("--spacing", default=None, choices=["leading", "trailing"],
                   help="where the steps sit (default: the policy's own)")
    p.add_argument("--out", type=Path, default=None, help="results JSON (default outputs/eval-policy/RUN.json)")
    p.set_defaults(func=_cmd_eval_policy)

    p = sub.add_parser("eval", help="closed-loop episodes of a policy, with or without a RoboFlow4D planner")
    p.add_argument("--env", default="PushCube-v1")
    p.add_argument("--policy", required=True, type=Path, help="a train-policy run folder (or its model folder)")
    p.add_argument("--planner", default=None,
                   help="a RoboFlow4D model folder, a ws://HOST:PORT of `roboflow4d serve`, or 'oracle' for the "
                        "expert's own flow (none: the base policy)")
    p.add_argument("--planner-token-file", type=Path, default=None,
                   help="the token of a served planner started with --token-file")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=None,
                   help="episode i runs on seed SEED + i (default 1000; LIBERO: initial state SEED + i, default 0)")
    _loop_options(p)
    p.add_argument("--video", type=Path, default=None, help="folder for GIFs of the first episodes")
    p.add_argument("--video-episodes", type=int, default=2)
    p.add_argument("--compile", action="store_true",
                   help="compile the policy and planner (torch.compile: faster, after a minute or two of warm-up)")
    p.add_argument("--workers", type=int, default=1,
                   help="processes, each with its own simulator and a block of the seeds (same sync-mode results)")
    p.add_argument("--sim-backend", default="cpu", choices=["cpu", "gpu", "auto"],
                   help="ManiSkill's physics: cpu (the default, as every recorded result), gpu, or auto (GPU when "
                        "one is visible); other physics give other episodes, so the results file records it")
    p.add_argument("--out", type=Path, default=None, help="results JSON (default outputs/eval/ENV.json)")
    readout_argument(p)
    p.add_argument("--plan-offset", type=float, default=None, metavar="METRES",
                   help="move each plan's goal this far in a random direction (the plan-error ladder)")
    p.add_argument("--plan-offset-from", type=Path, default=None, metavar="RESULTS",
                   help="instead, lengths drawn from the plans' goal errors in an eval --plan-error results file "
                        "(the ladder's rung of a world model's own in-loop error)")
    p.add_argument("--plan-error", action="store_true",
                   help="compare each plan with the oracle's from the same state and points (ManiSkill; in the "
                        "results per plan and per atomic task)")
    p.add_argument("--given-goal", action="store_true",
                   help="give the world model the oracle's goal in place of its own reading (ManiSkill; a model "
                        "with a goal): what a perfect goal reading would be worth")
    p.add_argument("--snap-goal", action="store_true",
                   help="bend each plan to end exactly at the goal its FlowDiT was given (its reading, or with "
                        "--given-goal the oracle's): what a FlowDiT that followed its goal would be worth")
    p.set_defaults(func=_cmd_eval)

    p = sub.add_parser("eval-suite", help="closed-loop evaluation over a LIBERO suite, in the paper's table layout")
    p.add_argument("--suite", required=True, help="libero_spatial, libero_object, libero_goal, libero_10 or libero_90")
    p.add_argument("--policy", required=True,
                   help="a policy folder, or a pattern with {task} (the task index), e.g. runs/lo{task}/policy")
    p.add_argument("--planner", default=None, help="a RoboFlow4D model folder or a pattern with {task}")
    p.add_argument("--tasks", type=int, nargs="*", default=None, help="task indices (default: all)")
    p.add_argument("--episodes", type=int, default=50, help="initial states per task, from 0")
    _loop_options(p)
    p.add_argument("--compile", action="store_true")
    p.add_argument("--workers", type=int, default=1, help="processes per task, each with its own simulator")
    p.add_argument("--out", type=Path, required=True,
                   help="folder for the per-task results, suite.json and the table (re-run to resume)")
    p.set_defaults(func=_cmd_eval_suite)

    p = sub.add_parser("eval-flow", help="flow errors of a model and of the static / mean-motion baselines")
    p.add_argument("--model", required=True, type=Path)
    p.add_argument("--flows", required=True, type=Path)
    p.add_argument("--split", default="val", choices=["train", "val", "test", "all"],
                   help="val: the held-out split that choices are made on; test: a sealed test file's episodes")
    p.add_argument("--train-flows", type=Path, default=None,
                   help="the model's training flow file, for the mean-motion baseline on a sealed test file")
    p.add_argument("--steps", type=int, default=None, help="denoising steps (default: the model's)")
    p.add_argument("--max-samples", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None,
                   help="results JSON (default outputs/eval-flow/MODEL_FLOWS_SPLIT.json)")
    readout_argument(p)
    p.set_defaults(func=_cmd_eval_flow)
