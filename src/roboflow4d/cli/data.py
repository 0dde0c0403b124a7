"""Commands that make data: collect, import-libero, make-flows, show-flows, goal-views, envs."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from roboflow4d.config import CollectConfig, FilterConfig, FlowConfig, SegmentConfig, TrackConfig
from roboflow4d.errors import RoboFlow4DError


def _cmd_collect(args: argparse.Namespace) -> None:
    from roboflow4d.data.collect import collect

    config = CollectConfig(env_id=args.env, num_demos=args.num_demos, seed=args.seed,
                           max_attempts=args.max_attempts, resolution=args.resolution,
                           sim_backend=args.sim_backend, show_goal=not args.hide_goal, wrist=args.wrist)
    report = collect(config, args.out, overwrite=args.overwrite, workers=args.workers)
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
                        val_from=args.val_from, test=args.test)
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


def _cmd_export(args: argparse.Namespace) -> None:
    from roboflow4d.data.export_lerobot import export_lerobot

    out = export_lerobot(args.demos, args.out, flows=args.flows, fps=args.fps, codec=args.codec)
    print(f"LeRobotDataset v3 in {out}")


def _cmd_import(args: argparse.Namespace) -> None:
    from roboflow4d.data.importing import (
        ImportSettings,
        import_recordings,
        read_folder,
        recording_folders,
        write_episodes,
    )
    from roboflow4d.data.robot import RobotModel

    if args.format == "tracks":
        from roboflow4d.data.import_tracks import episodes_from_tracks_file

        sign = ImportSettings(gripper_open=args.gripper_open).gripper_sign
        episodes = episodes_from_tracks_file(args.recordings, sign)
        written = write_episodes(episodes, len(episodes), args.out)
    else:
        robot = None  # a folder without joint states is tracked from its video
        if args.urdf is not None or args.format == "lerobot":
            if args.urdf is None or not args.gripper_links or args.tcp_link is None:
                raise RoboFlow4DError("gripper tracks by forward kinematics need --urdf, --gripper-links and "
                                      "--tcp-link")
            robot = RobotModel(args.urdf, args.gripper_links, args.tcp_link, args.joint_names)
        settings = ImportSettings(gripper_open=args.gripper_open,
                                  image_size=None if args.image_size is None else tuple(args.image_size))
        if args.format == "folder":
            folders = recording_folders(args.recordings)
            count, recordings = len(folders), (read_folder(f, args.fps) for f in folders)
        else:
            from roboflow4d.data.import_lerobot import lerobot_recordings

            count, recordings = lerobot_recordings(args.recordings, camera=args.camera, state_key=args.state_key,
                                                   joints=args.joint_columns, gripper_key=args.gripper_key,
                                                   gripper_index=args.gripper_index, calibration=args.calibration)
        written = import_recordings(recordings, count, args.out, robot, settings)
    print(f"{len(written)} episodes in {args.out}; next: roboflow4d make-flows --demos {args.out}")


def _cmd_goal_views(args: argparse.Namespace) -> None:
    from roboflow4d.data.goal_views import GoalViewsConfig, make_goal_views

    report = make_goal_views(args.flows, args.demos, args.out, GoalViewsConfig(views=args.views, seed=args.seed,
                                                                                 frame=args.frame))
    print(report.summary())
    print(f"goal views in {args.out}")

def add_commands(sub) -> None:
    """collect, import-libero, make-flows, show-flows, goal-views, envs."""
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
    p.add_argument("--workers", type=int, default=1,
                   help="processes, each with its own simulator (the same demos as one process: those of the "
                        "first --num-demos seeds that succeed)")
    p.add_argument("--wrist", action="store_true",
                   help="LIBERO: also store the wrist camera's view (for a policy with --set wrist_camera=true)")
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
    p = sub.add_parser("export", help="episodes and their flow plans as a LeRobotDataset v3 (parquet + mp4)")
    p.add_argument("--format", default="lerobot", choices=["lerobot"])
    p.add_argument("--demos", required=True, type=Path, help="a folder of episode files (collect, import-libero)")
    p.add_argument("--flows", type=Path, default=None,
                   help="a flow file of the same demos: each frame's flow plan becomes observation.flow_plan")
    p.add_argument("--out", required=True, type=Path, help="a new folder")
    p.add_argument("--fps", type=float, default=20.0, help="the demos' control rate (ManiSkill and LIBERO: 20)")
    p.add_argument("--codec", default="libx264", help="the videos' encoder (libx264, libsvtav1, ...)")
    p.set_defaults(func=_cmd_export)

    p = sub.add_parser("import", help="recordings made without a simulator -> episodes with 3D gripper tracks "
                                      "(forward kinematics of the robot's URDF)")
    p.add_argument("--format", default="folder", choices=["folder", "lerobot", "tracks"])
    p.add_argument("--recordings", required=True, type=Path,
                   help="a recording folder or a folder of them (layout: docs/guide.md, 'Your own robot'), a "
                        "LeRobotDataset v3 folder, or a tracks file of the official release (*_tracks.hdf5)")
    p.add_argument("--urdf", type=Path, default=None, help="folder, lerobot: the robot's URDF (meshes beside it)")
    p.add_argument("--gripper-links", nargs="+", default=None, help="folder, lerobot: the URDF links to track")
    p.add_argument("--tcp-link", default=None, help="folder, lerobot: the URDF link whose pose is the TCP pose")
    p.add_argument("--joint-names", nargs="+", default=None,
                   help="the URDF joints of joints.npy's columns, in order (default: its actuated joints)")
    p.add_argument("--gripper-open", default="positive", choices=["positive", "negative"],
                   help="which sign of gripper.npy opens the gripper (recorded in each episode)")
    p.add_argument("--image-size", type=int, nargs=2, default=None, metavar=("W", "H"),
                   help="resize the frames (the intrinsics are scaled to match); any aspect ratio")
    p.add_argument("--fps", type=float, default=20.0, help="the rate of frames and states without timestamps")
    p.add_argument("--camera", default=None, help="lerobot: the video key (default: the first)")
    p.add_argument("--state-key", default="observation.state", help="lerobot: the feature holding the joints")
    p.add_argument("--joint-columns", default=":", metavar="START:STOP",
                   help="lerobot: the state's columns that are the joint positions, in --joint-names order")
    p.add_argument("--gripper-key", default="action", help="lerobot: the feature holding the gripper command")
    p.add_argument("--gripper-index", type=int, default=-1, help="lerobot: its column")
    p.add_argument("--calibration", type=Path, default=None,
                   help="lerobot: JSON with 'intrinsic' and 'extrinsic' (robot base -> camera), when the dataset "
                        "holds none (or to replace its own)")
    p.add_argument("--out", required=True, type=Path, help="a new folder of episode files")
    p.set_defaults(func=_cmd_import)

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
    p.add_argument("--test", action="store_true",
                   help="a sealed test file: every episode is a test episode (demos from seeds nothing else used; "
                        "docs/guide.md)")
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
    p.add_argument("--out", type=Path, default=Path("outputs/flows.png"))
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

    p = sub.add_parser("envs", help="list the supported ManiSkill3 tasks and their instructions")
    p.set_defaults(func=_cmd_envs)
