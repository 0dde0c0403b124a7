"""Commands that train: train-flow (the world model) and train-policy."""

from __future__ import annotations

import argparse
from pathlib import Path

from roboflow4d.cli.options import set_threads
from roboflow4d.config import override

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
    set_threads(args)
    config = TrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, seed=args.seed,
                         save_every=args.save_every)
    folder = train_flow(args.flows, args.out, model_config, config, goal_views=args.goal_views,
                        start_views=args.start_views)
    print(f"model in {folder}")


def _cmd_train_policy(args: argparse.Namespace) -> None:
    from roboflow4d.policy.config import policy_preset
    from roboflow4d.policy.train import train_policy
    from roboflow4d.training import TrainConfig

    set_threads(args)
    config = policy_preset(args.preset).replace(denoiser=args.policy)
    if args.vision_weights:
        config = config.replace(vision="resnet18", vision_weights=args.vision_weights)
    if args.flow_noise is not None:
        config = config.replace(flow_noise_std=args.flow_noise)
    config = override(config, args.set)
    train = TrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, seed=args.seed,
                        save_every=args.save_every)
    folder = train_policy(args.demos, args.out, config, train, flow=args.flow, flows=args.flows,
                          max_plan_age=args.max_plan_age)
    print(f"policy in {folder}")


def training_arguments(p: argparse.ArgumentParser, *, batch_size: int) -> None:
    """The options every training command shares."""
    p.add_argument("--preset", default="cpu-tiny", help="cpu-tiny (default) or paper; train-flow also takes "
                   "the recipes stack-goal and pick-goal (docs/recipes.md)")
    p.add_argument("--out", required=True, type=Path, help="run folder (re-run the command to resume)")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch-size", type=int, default=batch_size)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--save-every", type=int, default=250,
                   help="steps between checkpoints (a re-run resumes from the last; the result does not depend on it)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a model option, e.g. --set depth=6 or --set diffusion.prediction_type=sample "
                        "(repeatable; the saved config records it)")

def add_commands(sub) -> None:
    """train-flow, train-policy."""
    p = sub.add_parser("train-flow", help="train the RoboFlow4D world model on a flow file")
    p.add_argument("--flows", required=True, type=Path)
    training_arguments(p, batch_size=32)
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
    p.add_argument("--demos", required=True, type=Path, nargs="+",
                   help="demo folders from `roboflow4d collect` (several: one multi-task policy on all of them)")
    p.add_argument("--policy", default="dp", choices=["dp", "dit"])
    p.add_argument("--flow", default="none", help="none, oracle, or model:DIR (a trained RoboFlow4D)")
    p.add_argument("--flows", type=Path, default=None, help="the flow file of these demos (for oracle / model)")
    training_arguments(p, batch_size=64)
    p.add_argument("--max-plan-age", type=int, default=8, help="training plans are up to this many steps old")
    p.add_argument("--flow-noise", type=float, default=None, help="metres of noise on training plans")
    p.add_argument("--vision-weights", default=None, help="a transformers ResNet-18 hub id or local folder")
    p.set_defaults(func=_cmd_train_policy)
