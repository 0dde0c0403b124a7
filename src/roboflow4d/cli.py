"""The ``roboflow4d`` command. Thin: it parses arguments, builds configs, and calls library functions."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from roboflow4d.config import CollectConfig, FilterConfig, FlowConfig, SegmentConfig, TrackConfig, override
from roboflow4d.errors import RoboFlow4DError


def _cmd_collect(args: argparse.Namespace) -> None:
    from roboflow4d.data.collect import collect

    config = CollectConfig(env_id=args.env, num_demos=args.num_demos, seed=args.seed,
                           max_attempts=args.max_attempts, resolution=args.resolution,
                           sim_backend=args.sim_backend, show_goal=not args.hide_goal)
    report = collect(config, args.out, overwrite=args.overwrite)
    print(report.summary())
    if len(report.kept) < config.num_demos:
        print(f"warning: asked for {config.num_demos} demos but only {len(report.kept)} succeeded within "
              f"{config.attempts} seeds; raise --max-attempts to try more seeds", file=sys.stderr)
    print(f"demos in {args.out}")


def _flow_config(args: argparse.Namespace) -> FlowConfig:
    return FlowConfig(
        num_points=args.num_points, num_keyframes=args.num_keyframes, gamma=args.gamma,
        keyframe_warp=args.keyframe_warp, history=args.history, first_frame=args.first_frame,
        stride=args.stride, val_fraction=args.val_fraction, split_seed=args.seed,
        tracks=TrackConfig(method=args.track_method, num_candidates=max(args.candidates, args.num_points),
                           query_frame=args.query_frame, seed=args.seed),
        filters=FilterConfig(static_max_motion=args.static_max_motion, outlier_mad_k=args.outlier_mad_k,
                             outlier_min_distance=args.outlier_min_distance, max_step=args.max_step),
        segments=SegmentConfig(debounce=args.debounce, min_length=args.l_min),
    )


def _cmd_make_flows(args: argparse.Namespace) -> None:
    from roboflow4d.data.flows import make_flows

    report = make_flows(args.demos, args.out, _flow_config(args), teacher_file=args.teacher_features,
                        val_from=args.val_from)
    print(report.summary())
    print(f"flows in {args.out}")


def _cmd_show_flows(args: argparse.Namespace) -> None:
    from roboflow4d.viz.flows import draw_flow_sample

    print(f"picture in {draw_flow_sample(args.flows, args.index, args.out)}")


def _cmd_envs(args: argparse.Namespace) -> None:
    from roboflow4d.envs import libero
    from roboflow4d.envs.maniskill import INSTRUCTIONS

    for env_id, instruction in sorted(INSTRUCTIONS.items()):
        print(f"{env_id:22s} {instruction}")
    try:
        for suite in libero.SUITES:
            for index in range(libero.suite_size(suite)):
                task = libero.get_task(f"{suite}/{index}")
                print(f"{task.env_id:22s} {task.instruction}")
    except RoboFlow4DError as err:
        print(f"(LIBERO suites {', '.join(libero.SUITES)}: {err})")


def _cmd_import_libero(args: argparse.Namespace) -> None:
    from roboflow4d.data.collect_libero import import_libero_file

    written = import_libero_file(args.file, args.env, args.out, resolution=args.resolution)
    print(f"{len(written)} episodes in {args.out}")


ABLATIONS = {  # --ablate NAME -> the ModelConfig switch it turns off
    "context-tokens": "use_context_tokens", "query-points": "use_query_points", "alignment": "use_alignment",
    "point-features": "point_image_features",
}


def _cmd_train_flow(args: argparse.Namespace) -> None:
    from roboflow4d.model.config import preset
    from roboflow4d.model.train import TrainConfig, train_flow

    model_config = preset(args.preset)
    if args.vision_weights or args.text_weights:
        model_config = model_config.replace(vision_weights=args.vision_weights, text_weights=args.text_weights)
    if args.image_size:
        model_config = model_config.replace(image_size=args.image_size)
    if args.ablate:
        model_config = model_config.replace(**{ABLATIONS[name]: False for name in args.ablate})
    model_config = override(model_config, args.set)
    _set_threads(args)
    config = TrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, seed=args.seed)
    folder = train_flow(args.flows, args.out, model_config, config, goal_views=args.goal_views,
                        start_views=args.start_views)
    print(f"model in {folder}")


def _cmd_goal_views(args: argparse.Namespace) -> None:
    from roboflow4d.data.goal_views import GoalViewsConfig, make_goal_views

    report = make_goal_views(args.flows, args.demos, args.out, GoalViewsConfig(views=args.views, seed=args.seed,
                                                                                 frame=args.frame))
    print(report.summary())
    print(f"goal views in {args.out}")


def _cmd_train_policy(args: argparse.Namespace) -> None:
    from roboflow4d.policy.config import policy_preset
    from roboflow4d.policy.train import train_policy
    from roboflow4d.training import TrainConfig

    _set_threads(args)
    config = policy_preset(args.preset).replace(denoiser=args.policy)
    if args.vision_weights:
        config = config.replace(vision="resnet18", vision_weights=args.vision_weights)
    if args.flow_noise is not None:
        config = config.replace(flow_noise_std=args.flow_noise)
    config = override(config, args.set)
    train = TrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, seed=args.seed)
    folder = train_policy(args.demos, args.out, config, train, flow=args.flow, flows=args.flows,
                          max_plan_age=args.max_plan_age)
    print(f"policy in {folder}")


def _cmd_eval_policy(args: argparse.Namespace) -> None:
    from roboflow4d.fileio import write_json
    from roboflow4d.policy.train import evaluate_policy

    result = evaluate_policy(args.run, max_samples=args.max_samples, seed=args.seed, steps=args.steps,
                             spacing=args.spacing)
    print(json.dumps(result, indent=2))
    out = args.out or Path(args.run) / "eval_val.json"
    write_json(out, result)
    print(f"saved {out}")


def _loop_config(args: argparse.Namespace, env_id: str):
    from roboflow4d.evaluate.closed_loop import default_max_steps
    from roboflow4d.loop.config import LoopConfig

    return LoopConfig(replan=args.replan, replan_every=args.replan_every, replan_unit=args.replan_unit,
                      max_steps_per_plan=args.max_steps_per_plan,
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
    p.add_argument("--mode", default="sync", choices=["sync", "async"])
    p.add_argument("--planner-timeout", type=float, default=10.0, help="seconds")
    p.add_argument("--fallback", default="last_plan", choices=["last_plan", "no_plan"])
    p.add_argument("--plan-samples", type=int, default=1)
    p.add_argument("--max-plan-spread", type=float, default=0.0, help="metres; 0 disables the check")


def _cmd_eval(args: argparse.Namespace) -> None:
    from roboflow4d.evaluate.closed_loop import default_seed, evaluate_closed_loop

    out = args.out or Path("outputs/eval") / f"{args.env.replace('/', '_')}.json"
    seed = default_seed(args.env) if args.seed is None else args.seed
    evaluate_closed_loop(args.env, args.policy, args.planner, episodes=args.episodes, seed=seed,
                         loop=_loop_config(args, args.env), out=out, video_dir=args.video,
                         video_episodes=args.video_episodes, compile=args.compile, workers=args.workers,
                         sim_backend=args.sim_backend, readout=args.readout)
    print(Path(out).with_suffix(".md").read_text())
    print(f"results in {out}")


def _cmd_eval_suite(args: argparse.Namespace) -> None:
    from roboflow4d.evaluate.suite import evaluate_suite

    table = evaluate_suite(args.suite, str(args.policy), None if args.planner is None else str(args.planner),
                           tasks=args.tasks, episodes=args.episodes, loop_for=lambda env: _loop_config(args, env),
                           out_dir=args.out, compile=args.compile)
    print(table)


def _cmd_eval_flow(args: argparse.Namespace) -> None:
    from roboflow4d.evaluate.flow_metrics import evaluate_flow
    from roboflow4d.fileio import provenance, write_json

    result = evaluate_flow(args.model, args.flows, split=args.split, steps=args.steps, seed=args.seed,
                           max_samples=args.max_samples, readout=args.readout)
    print(json.dumps(result, indent=2))
    out = args.out or Path(args.model) / f"eval_{args.split}.json"
    write_json(out, {**result, "model": str(args.model), "flows": str(args.flows),
                     **provenance(args.argv)})
    print(f"saved {out}")


def _cmd_plan(args: argparse.Namespace) -> None:
    from roboflow4d.model.planning import plan_from_files

    result = plan_from_files(args.model, args.image, args.instruction, history=args.history, points=args.points,
                             steps=args.steps, num_samples=args.num_samples, seed=args.seed, goal=args.goal,
                             out=args.out, readout=args.readout)
    print(f"plan {result['shape']} in {result['latency_s'] * 1000:.1f} ms -> {args.out}")


def _cmd_info(args: argparse.Namespace) -> None:
    from roboflow4d.model.config import preset
    from roboflow4d.model.summary import describe

    title = f"preset {args.preset}" + "".join(f" --set {a}" for a in args.set)
    print(describe(override(preset(args.preset), args.set), title, compare_to_paper=args.preset == "paper"
                   and not args.set))


def _cmd_demo(args: argparse.Namespace) -> None:
    from roboflow4d.demo import run_demo

    run_demo(Path(args.out), episodes=args.episodes, compile=args.compile)


def _cmd_reproduce(args: argparse.Namespace) -> None:
    from roboflow4d.reproduce import ReproduceConfig, reproduce
    from roboflow4d.reproduce.report import write_report

    config = ReproduceConfig(tasks=tuple(args.tasks), episodes=args.episodes, policy_steps=args.policy_steps,
                             world_steps=args.world_steps, threads=args.threads, workers=args.workers)
    work = Path(args.work).resolve()
    if args.report:
        print(f"report in {write_report(config, work, args.results)}")
        return
    print(f"report in {reproduce(config, work, args.results, only=args.only, dry_run=args.dry_run)}")


def _training_arguments(p: argparse.ArgumentParser, *, batch_size: int) -> None:
    """The options every training command shares."""
    p.add_argument("--preset", default="cpu-tiny", help="cpu-tiny (default) or paper; train-flow also takes "
                   "the recipes stack-goal and pick-goal (docs/recipes.md)")
    p.add_argument("--out", required=True, type=Path, help="run folder (re-run the command to resume)")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch-size", type=int, default=batch_size)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a model option, e.g. --set depth=6 or --set diffusion.prediction_type=sample "
                        "(repeatable; the saved config records it)")


def _readout_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--readout", action="append", default=[], metavar="KEY=VALUE",
                   help="how the goal reader is read, e.g. glimpse_spread=1.5 or fallback_peak=0.25 (no retraining)")


def _set_threads(args: argparse.Namespace) -> None:
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="roboflow4d", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("collect", help="expert demonstrations, rendered, one HDF5 file per episode")
    p.add_argument("--env", required=True,
                   help="ManiSkill3 task id, e.g. PushCube-v1, or LIBERO suite/task, e.g. libero_object/0 "
                        "(`roboflow4d envs` lists them)")
    p.add_argument("--num-demos", type=int, default=10, help="successful demos to keep")
    p.add_argument("--seed", type=int, default=0, help="first seed; seeds are tried in order")
    p.add_argument("--max-attempts", type=int, default=0, help="seeds to try at most (0: 2 * num-demos + 10)")
    p.add_argument("--resolution", type=int, default=128, help="camera width = height in pixels")
    p.add_argument("--sim-backend", default="auto", choices=["auto", "cpu", "gpu"])
    p.add_argument("--hide-goal", action="store_true",
                   help="keep goal markers hidden from the camera where the task hides them (PickCube)")
    p.add_argument("--overwrite", action="store_true", help="delete the folder's episodes and start afresh")
    p.add_argument("--out", required=True, type=Path)
    p.set_defaults(func=_cmd_collect)

    p = sub.add_parser("import-libero", help="episodes from a LIBERO demonstration file (official schema)")
    p.add_argument("file", type=Path, help="a *_demo.hdf5 file")
    p.add_argument("--env", required=True, help="its task, e.g. libero_object/0")
    p.add_argument("--resolution", type=int, default=128)
    p.add_argument("--out", required=True, type=Path)
    p.set_defaults(func=_cmd_import_libero)

    d = FlowConfig()
    p = sub.add_parser("make-flows", help="tracked demos -> goal-oriented 3D gripper flow samples (HDF5)")
    p.add_argument("--demos", required=True, nargs="+", type=Path, help="one or more demo folders")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--num-points", type=int, default=d.num_points, help="N points per flow")
    p.add_argument("--num-keyframes", type=int, default=d.num_keyframes, help="K keyframes per flow")
    p.add_argument("--gamma", type=float, default=d.gamma, help="keyframe warp; > 1 denser near the goal")
    p.add_argument("--keyframe-warp", default=d.keyframe_warp, choices=["goal", "paper"],
                   help="goal: 1-(1-k/(K-1))^gamma, dense near the goal; paper: the printed (k/(K-1))^gamma")
    p.add_argument("--history", type=int, default=d.history, help="n image frames per sample")
    p.add_argument("--first-frame", action="store_true",
                   help="the oldest history frame is the episode's first, the others end at the start frame")
    p.add_argument("--stride", type=int, default=d.stride, help="start-frame stride inside a segment")
    p.add_argument("--debounce", type=int, default=d.segments.debounce, help="frames a gripper change must hold")
    p.add_argument("--l-min", type=int, default=d.segments.min_length, help="shortest segment kept, frames")
    p.add_argument("--track-method", default=d.tracks.method, choices=["mask", "mesh"])
    p.add_argument("--candidates", type=int, default=d.tracks.num_candidates, help="points tracked before filtering")
    p.add_argument("--query-frame", default=d.tracks.query_frame, choices=["first", "start"],
                   help="first: one set of points per episode, chosen in its first frame (later samples may "
                        "start with some hidden); start: each sample's points are chosen among the gripper "
                        "pixels of its own start frame, as the planner chooses them at run time")
    p.add_argument("--static-max-motion", type=float, default=d.filters.static_max_motion)
    p.add_argument("--outlier-mad-k", type=float, default=d.filters.outlier_mad_k)
    p.add_argument("--outlier-min-distance", type=float, default=d.filters.outlier_min_distance)
    p.add_argument("--max-step", type=float, default=d.filters.max_step)
    p.add_argument("--val-fraction", type=float, default=d.val_fraction, help="episodes held out")
    p.add_argument("--val-from", type=Path, default=None, metavar="FLOWS.h5",
                   help="hold out the episodes (by seed) held out in this earlier flow file, instead of "
                        "--val-fraction: a grown dataset keeps its validation episodes")
    p.add_argument("--seed", type=int, default=0, help="seed of the point choice and the split")
    p.add_argument("--teacher-features", type=Path, default=None,
                   help="HDF5 of 3D teacher features per episode (default: the geometric teacher)")
    p.set_defaults(func=_cmd_make_flows)

    p = sub.add_parser("show-flows", help="draw one flow sample on its image and in 3D")
    p.add_argument("--flows", required=True, type=Path)
    p.add_argument("--index", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("flows.png"))
    p.set_defaults(func=_cmd_show_flows)

    p = sub.add_parser("goal-views", help="each training episode's first frame rendered with its goal marker "
                                          "elsewhere, for a goal reader to learn from (train-flow --goal-views)")
    p.add_argument("--flows", required=True, type=Path, help="a flow file made with make-flows --first-frame")
    p.add_argument("--demos", required=True, nargs="+", type=Path, help="the demo folders make-flows read")
    p.add_argument("--views", type=int, default=24, help="views per training episode")
    p.add_argument("--seed", type=int, default=0, help="seed of the marker positions' draws")
    p.add_argument("--frame", default="first", help="first: each episode's first frame (for --goal-views); carry: "
                                                    "frames of its last atomic task, replayed (for --start-views)")
    p.add_argument("--out", required=True, type=Path)
    p.set_defaults(func=_cmd_goal_views)

    p = sub.add_parser("train-flow", help="train the RoboFlow4D world model on a flow file")
    p.add_argument("--flows", required=True, type=Path)
    _training_arguments(p, batch_size=32)
    p.add_argument("--image-size", type=int, default=None, help="encoder input size (default: the preset's)")
    p.add_argument("--vision-weights", default=None, help="DINOv2 hub id or local folder")
    p.add_argument("--text-weights", default=None, help="SigLIP hub id or local folder (text + global image)")
    p.add_argument("--ablate", action="append", choices=sorted(ABLATIONS), default=[],
                   help="train without this module (repeatable): the paper's ablation")
    p.add_argument("--goal-views", type=Path, default=None, metavar="VIEWS.h5",
                   help="goal views of the training episodes (`roboflow4d goal-views`) that the goal reader "
                        "also learns from")
    p.add_argument("--start-views", type=Path, default=None, metavar="VIEWS.h5",
                   help="carry views (`roboflow4d goal-views --frame carry`) that the start frame's glimpse head "
                        "(goal.reader.start_head) also learns from; with --goal-views")
    p.set_defaults(func=_cmd_train_flow)

    p = sub.add_parser("train-policy", help="train a diffusion policy (dp or dit), with or without flow plans")
    p.add_argument("--demos", required=True, type=Path, help="demo folder from `roboflow4d collect`")
    p.add_argument("--policy", default="dp", choices=["dp", "dit"])
    p.add_argument("--flow", default="none", help="none, oracle, or model:DIR (a trained RoboFlow4D)")
    p.add_argument("--flows", type=Path, default=None, help="the flow file of these demos (for oracle / model)")
    _training_arguments(p, batch_size=64)
    p.add_argument("--max-plan-age", type=int, default=8, help="training plans are up to this many steps old")
    p.add_argument("--flow-noise", type=float, default=None, help="metres of noise on training plans")
    p.add_argument("--vision-weights", default=None, help="a transformers ResNet-18 hub id or local folder")
    p.set_defaults(func=_cmd_train_policy)

    p = sub.add_parser("eval-policy", help="held-out action error of a train-policy run")
    p.add_argument("--run", required=True, type=Path, help="the --out folder of train-policy")
    p.add_argument("--max-samples", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=None, help="DDIM steps (default: the policy's own)")
    p.add_argument("--spacing", default=None, choices=["leading", "trailing"],
                   help="where the steps sit (default: the policy's own)")
    p.add_argument("--out", type=Path, default=None, help="default: RUN/eval_val.json")
    p.set_defaults(func=_cmd_eval_policy)

    p = sub.add_parser("eval", help="closed-loop episodes of a policy, with or without a RoboFlow4D planner")
    p.add_argument("--env", default="PushCube-v1")
    p.add_argument("--policy", required=True, type=Path, help="a train-policy run folder (or its model folder)")
    p.add_argument("--planner", type=Path, default=None,
                   help="a RoboFlow4D model folder, or 'oracle' for the expert's own flow (none: the base policy)")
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
    _readout_argument(p)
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
    p.add_argument("--out", type=Path, required=True, help="folder for the per-task results and the table")
    p.set_defaults(func=_cmd_eval_suite)

    p = sub.add_parser("eval-flow", help="flow errors of a model and of the static / mean-motion baselines")
    p.add_argument("--model", required=True, type=Path)
    p.add_argument("--flows", required=True, type=Path)
    p.add_argument("--split", default="val", choices=["train", "val", "all"])
    p.add_argument("--steps", type=int, default=None, help="denoising steps (default: the model's)")
    p.add_argument("--max-samples", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None)
    _readout_argument(p)
    p.set_defaults(func=_cmd_eval_flow)

    p = sub.add_parser("plan", help="one flow plan for one observation")
    p.add_argument("--model", required=True, type=Path)
    p.add_argument("--image", required=True, type=Path)
    p.add_argument("--history", nargs="*", type=Path, default=[],
                   help="earlier frames, oldest first; for a model trained on make-flows --first-frame, the "
                        "first of them is the episode's first frame")
    p.add_argument("--instruction", required=True)
    p.add_argument("--points", type=Path, default=None, help="JSON [[u, v], ...] or .npy of query points")
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--num-samples", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    _readout_argument(p)
    p.add_argument("--goal", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                   help="metres, world frame: where the gripper's points are to end around, in place of the goal "
                        "the model reads (a model with a goal)")
    p.add_argument("--out", type=Path, default=Path("plan.json"))
    p.set_defaults(func=_cmd_plan)

    p = sub.add_parser("info", help="parameter count of a model preset, by module")
    p.add_argument("--preset", default="cpu-tiny")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a model option, as in train-flow (repeatable)")
    p.set_defaults(func=_cmd_info)

    p = sub.add_parser("envs", help="list the supported ManiSkill3 tasks and their instructions")
    p.set_defaults(func=_cmd_envs)

    from roboflow4d.reproduce import ReproduceConfig

    r = ReproduceConfig()
    p = sub.add_parser("reproduce", help="the paper's ManiSkill3 table, stage by stage (resumable)")
    p.add_argument("--work", type=Path, default=Path("runs/reproduce"), help="demos, flows and checkpoints")
    p.add_argument("--results", type=Path, default=Path("docs/results/maniskill"),
                   help="the stage records (small JSON, meant to be committed)")
    p.add_argument("--tasks", nargs="+", default=list(r.tasks))
    p.add_argument("--episodes", type=int, default=r.episodes, help="closed-loop episodes per arm")
    p.add_argument("--policy-steps", type=int, default=r.policy_steps)
    p.add_argument("--world-steps", type=int, default=r.world_steps)
    p.add_argument("--threads", type=int, default=r.threads, help="torch threads of each training")
    p.add_argument("--workers", type=int, default=r.workers,
                   help="processes per closed-loop evaluation (eval --workers); like --threads, re-runs nothing")
    p.add_argument("--only", nargs="+", default=None, help="stage names (e.g. eval-dp-model), TASK/STAGE or tasks")
    p.add_argument("--dry-run", action="store_true", help="print the commands that would run")
    p.add_argument("--report", action="store_true", help="only rewrite docs/results/maniskill.md from the records")
    p.set_defaults(func=_cmd_reproduce)

    p = sub.add_parser("demo", help="the main job on the embedded default (what `make demo` runs)")
    p.add_argument("--out", type=Path, default=Path("outputs/demo"))
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--compile", action="store_true",
                   help="compile the policy and planner (torch.compile: faster, after a minute or two of warm-up)")
    p.set_defaults(func=_cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.argv = ["roboflow4d", *(sys.argv[1:] if argv is None else argv)]  # for the records a command writes
    try:
        args.func(args)
    except RoboFlow4DError as err:
        print(f"roboflow4d {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"roboflow4d {args.command}: interrupted; finished work is kept, re-run to continue",
              file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
