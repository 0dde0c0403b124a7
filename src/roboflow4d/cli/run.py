"""Commands that use trained models or run the whole pipeline: plan, serve, info, demo, reproduce."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from roboflow4d.cli.options import readout_argument
from roboflow4d.config import override


def _cmd_plan(args: argparse.Namespace) -> None:
    from roboflow4d.model.planning import plan_from_files

    result = plan_from_files(args.model or args.planner, args.image, args.instruction, history=args.history,
                             points=args.points, steps=args.steps, num_samples=args.num_samples, seed=args.seed,
                             goal=args.goal, out=args.out, readout=args.readout, token_file=args.token_file,
                             snap=args.snap_goal)
    for warning in result["warnings"]:
        print(warning, file=sys.stderr)
    print(f"plan {result['shape']} in {result['latency_s'] * 1000:.1f} ms -> {args.out}")


def _cmd_serve(args: argparse.Namespace) -> None:
    from roboflow4d.serve.server import serve_model

    serve_model(args.model, args.host, args.port, token_file=args.token_file, compile=args.compile,
                max_request_bytes=args.max_request_mb * 2**20, snap=args.snap_goal)


def _cmd_info(args: argparse.Namespace) -> None:
    from roboflow4d.model.config import preset
    from roboflow4d.model.summary import describe

    title = f"preset {args.preset}" + "".join(f" --set {a}" for a in args.set)
    print(describe(override(preset(args.preset), args.set), title, compare_to_paper=args.preset == "paper"
                   and not args.set))


def _cmd_demo(args: argparse.Namespace) -> None:
    from roboflow4d.demo import run_demo

    run_demo(Path(args.out), episodes=args.episodes, env_id=args.task, compile=args.compile)


def _cmd_reproduce(args: argparse.Namespace) -> None:
    from roboflow4d.reproduce import ReproduceConfig, reproduce
    from roboflow4d.reproduce.report import write_report

    config = ReproduceConfig(tasks=tuple(args.tasks), demos=args.demos, episodes=args.episodes,
                             policy_steps=args.policy_steps, world_steps=args.world_steps, threads=args.threads,
                             workers=args.workers, sealed=args.sealed)
    work = Path(args.work).resolve()
    if args.report:
        print(f"report in {write_report(config, work, args.results)}")
        return
    print(f"report in {reproduce(config, work, args.results, only=args.only, rerun=args.rerun, dry_run=args.dry_run)}")

def snap_argument(p) -> None:
    p.add_argument("--snap-goal", action="store_true",
                   help="end every plan exactly at the goal the model reads (a model with a goal; the shipped "
                        "PickCube planner is evaluated so)")


def add_commands(sub) -> None:
    """plan, serve, info, reproduce, demo."""
    p = sub.add_parser("plan", help="one flow plan for one observation")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--model", type=Path, help="a RoboFlow4D model folder")
    which.add_argument("--planner", metavar="URL", help="instead, a ws://HOST:PORT of `roboflow4d serve`")
    p.add_argument("--token-file", type=Path, default=None, help="the served planner's token, if it needs one")
    p.add_argument("--image", required=True, type=Path)
    p.add_argument("--history", nargs="*", type=Path, default=[],
                   help="earlier frames, oldest first; for a model trained on make-flows --first-frame, the "
                        "first of them is the episode's first frame")
    p.add_argument("--instruction", required=True)
    p.add_argument("--points", type=Path, default=None, help="JSON [[u, v], ...] or .npy of query points")
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--num-samples", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    readout_argument(p)
    p.add_argument("--goal", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                   help="metres, world frame: where the gripper's points are to end around, in place of the goal "
                        "the model reads (a model with a goal)")
    snap_argument(p)
    p.add_argument("--out", type=Path, default=Path("outputs/plan.json"))
    p.set_defaults(func=_cmd_plan)

    p = sub.add_parser("serve", help="a RoboFlow4D model as a planner service (websockets), for eval/plan --planner")
    p.add_argument("--model", required=True, type=Path, help="a RoboFlow4D model folder (or its train-flow run)")
    p.add_argument("--host", default="127.0.0.1", help="the address to listen on (beyond loopback: --token-file)")
    p.add_argument("--port", type=int, default=8765)
    p.add_argument("--token-file", type=Path, default=None,
                   help="a file holding a secret token every request must carry ('Authorization: Bearer TOKEN')")
    p.add_argument("--max-request-mb", type=float, default=16.0, help="larger requests are refused")
    p.add_argument("--compile", action="store_true", help="compile the planner (torch.compile) before serving")
    snap_argument(p)
    p.set_defaults(func=_cmd_serve)

    p = sub.add_parser("info", help="parameter count of a model preset, by module")
    p.add_argument("--preset", default="cpu-tiny")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a model option, as in train-flow (repeatable)")
    p.set_defaults(func=_cmd_info)

    from roboflow4d.reproduce import ReproduceConfig

    r = ReproduceConfig()
    p = sub.add_parser("reproduce", help="the paper's ManiSkill3 table, stage by stage (resumable)")
    p.add_argument("--work", type=Path, default=Path("runs/reproduce"), help="demos, flows and checkpoints")
    p.add_argument("--results", type=Path, default=Path("docs/results/maniskill"),
                   help="the stage records (small JSON, meant to be committed)")
    p.add_argument("--tasks", nargs="+", default=list(r.tasks))
    p.add_argument("--demos", type=int, default=r.demos,
                   help="motion-planned demos per task (the paper's protocol: 100; another count re-runs the task)")
    p.add_argument("--episodes", type=int, default=r.episodes, help="closed-loop episodes per arm")
    p.add_argument("--policy-steps", type=int, default=r.policy_steps)
    p.add_argument("--world-steps", type=int, default=r.world_steps)
    p.add_argument("--threads", type=int, default=r.threads, help="torch threads of each training")
    p.add_argument("--workers", type=int, default=r.workers,
                   help="processes per closed-loop evaluation (eval --workers); like --threads, re-runs nothing")
    p.add_argument("--only", nargs="+", default=None, help="stage names (e.g. eval-dp-model), TASK/STAGE or tasks")
    p.add_argument("--rerun", nargs="+", default=None,
                   help="stages (NAME or TASK/NAME) to run again though recorded, e.g. world-test after the world "
                        "model was trained again (with --only to run only those): a result that differs replaces "
                        "the record, the same one is listed under rebuilt; a sealed stage's run joins the ledger")
    p.add_argument("--sealed", action="store_true",
                   help="also the sealed table: every arm on the sealed seeds, the headline arms with each training "
                        "seed (once, at the end: each run is listed in the task's sealed_ledger.json)")
    p.add_argument("--dry-run", action="store_true", help="print the commands that would run")
    p.add_argument("--report", action="store_true", help="only rewrite docs/results/maniskill.md from the records")
    p.set_defaults(func=_cmd_reproduce)

    p = sub.add_parser("demo", help="the main job on the embedded default (what `make demo` runs)")
    p.add_argument("--out", type=Path, default=Path("outputs/demo"))
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--task", default="PushCube-v1", help="a task with shipped checkpoints (checkpoints/)")
    p.add_argument("--compile", action="store_true",
                   help="compile the policy and planner (torch.compile: faster, after a minute or two of warm-up)")
    p.set_defaults(func=_cmd_demo)
