"""How exact are gripper tracks made by forward kinematics, and how do calibration and joint errors move them?

usage: python scripts/import_error.py --demos DIR [--count 10] [--out docs/results/import.json]

Each ManiSkill demo of DIR is imported as a robot recording would be (joint positions, the camera calibration
in the Panda's base frame; `roboflow4d.data.importing`), with and without injected errors: joint noise
(Gaussian, 0.01 rad per joint and frame) and a calibration error (the camera moved 1 cm in a random
direction and turned 1 degree about a random axis). For the simulator's own tracked points (make-flows'
choice), it reports the median and 95th percentile over visible points and frames of the 3D error in the
base frame and of the pixel error of their projections. Path (c), tracks from the video (recordings without
joint states: OpenCV's Lucas-Kanade from the gripper mask of the first frame, lifted with depth), is measured
on other demos than those its window was chosen on (``--video-first``), against leaving the points where
they start. Writes a JSON record and a markdown table beside it.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from roboflow4d.config import FilterConfig, TrackConfig
from roboflow4d.data.episodes import episode_files, read_episode
from roboflow4d.data.importing import ImportSettings, RecordedDemo, episode_from_recording
from roboflow4d.data.robot import RobotModel
from roboflow4d.data.tracks import gripper_tracks, track_points
from roboflow4d.fileio import provenance, write_json
from roboflow4d.geometry import invert_pose, project, transform

JOINTS = [f"panda_joint{i}" for i in range(1, 8)] + ["panda_finger_joint1", "panda_finger_joint2"]
CASES = {"exact": (0.0, 0.0, 0.0), "joints 0.01 rad": (0.01, 0.0, 0.0), "calibration 1 cm / 1 deg": (0.0, 0.01, 1.0),
         "both": (0.01, 0.01, 1.0)}


def rotation(axis: np.ndarray, degrees: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = np.radians(degrees)
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


def recording(episode, base: np.ndarray, rng, joint_noise: float, shift: float, turn: float) -> RecordedDemo:
    extrinsic = np.vstack([episode.frames["extrinsic"][0], [0, 0, 0, 1]]) @ base
    error = np.eye(4)
    error[:3, :3] = rotation(rng.normal(size=3), turn)
    direction = rng.normal(size=3)
    error[:3, 3] = shift * direction / np.linalg.norm(direction)
    joints = episode.frames["qpos"] + rng.normal(0, joint_noise, episode.frames["qpos"].shape) * (joint_noise > 0)
    times = np.arange(len(joints)) / 20.0
    actions = np.vstack([episode.actions, episode.actions[-1:]])
    return RecordedDemo("demo", episode.instruction, episode.frames["rgb"], times,
                        episode.frames["intrinsic"][0].astype(np.float64), (error @ extrinsic)[:3], joints, times,
                        actions[:, -1], actions=actions)


def video_errors(files: list[Path], seed: int) -> dict:
    """Path (c) on each demo: every tracked point against the simulator's track of the pixel it started on."""
    from roboflow4d.data.tracks import visibility
    from roboflow4d.data.video_tracks import VideoTrackConfig, lk_tracks
    from roboflow4d.geometry import backproject, transform_each

    tracked, static, alive = [], [], []
    for path in files:
        ep = read_episode(path)
        seg, depth = ep.frames["segmentation"], ep.depth_m
        mask = np.isin(seg[0], ep.link_seg_ids)
        points, uv, vis = lk_tracks(ep.frames["rgb"], depth, ep.frames["intrinsic"], ep.frames["extrinsic"], mask,
                                    np.random.default_rng(seed), VideoTrackConfig())
        r, c = np.floor(uv[0, :, 1]).astype(int), np.floor(uv[0, :, 0]).astype(int)
        world = backproject(r, c, depth[0, r, c], ep.frames["intrinsic"][0], ep.frames["extrinsic"][0])
        link_of = {int(s): i for i, s in enumerate(ep.link_seg_ids)}
        links = np.array([link_of[int(s)] for s in seg[0, r, c]])
        exact = track_points(ep, links, transform_each(world, invert_pose(ep.frames["link_poses"][0, links])))
        seen = visibility(ep, exact, 0.01)[1] > 0
        tracked.append(np.linalg.norm(points - exact, axis=-1)[seen])
        static.append(np.linalg.norm(points[:1] - exact, axis=-1)[seen])
        alive.append(float(vis[-1].mean()))
    a, b = np.concatenate(tracked), np.concatenate(static)
    return {"episodes": len(files), "first": files[0].name, "config": VideoTrackConfig().__dict__,
            "tracked_median_mm": float(np.median(a) * 1e3), "tracked_p90_mm": float(np.quantile(a, 0.9) * 1e3),
            "static_median_mm": float(np.median(b) * 1e3), "static_p90_mm": float(np.quantile(b, 0.9) * 1e3),
            "alive_at_end": float(np.mean(alive)), "points": int(len(a))}


def main() -> None:
    import mani_skill

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--demos", required=True, type=Path)
    parser.add_argument("--count", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--video-first", type=int, default=10, help="path (c) runs on demos from this one on")
    parser.add_argument("--video-count", type=int, default=20)
    parser.add_argument("--out", type=Path, default=Path("docs/results/import.json"))
    args = parser.parse_args()
    start = time.time()
    urdf = Path(mani_skill.__file__).parent / "assets/robots/panda/panda_v2.urdf"
    errors = {case: {"3d_m": [], "pixels": []} for case in CASES}
    files = episode_files(args.demos)[: args.count]
    rng = np.random.default_rng(args.seed)
    for path in files:
        episode = read_episode(path)
        robot = RobotModel(urdf, list(episode.links), "panda_hand_tcp", JOINTS)
        base = episode.frames["link_poses"][0, 0] @ invert_pose(robot.link_poses(episode.frames["qpos"][:1])[0, 0])
        tracks = gripper_tracks(episode, 32, TrackConfig(), FilterConfig())
        exact = transform(tracks.points, invert_pose(base))
        visible = tracks.visibility > 0
        for case, noise in CASES.items():
            imported = episode_from_recording(recording(episode, base, rng, *noise), robot, ImportSettings(), seed=0)
            ours = track_points(imported, tracks.link_index, tracks.local)
            errors[case]["3d_m"].append(np.linalg.norm(ours - exact, axis=-1)[visible])
            uv, _ = project(ours, imported.frames["intrinsic"], imported.frames["extrinsic"])
            errors[case]["pixels"].append(np.linalg.norm(uv - tracks.uv, axis=-1)[visible])
    rows = {}
    for case, found in errors.items():
        d3, px = np.concatenate(found["3d_m"]), np.concatenate(found["pixels"])
        rows[case] = {"3d_median_mm": float(np.median(d3) * 1e3), "3d_p95_mm": float(np.quantile(d3, 0.95) * 1e3),
                      "pixel_median": float(np.median(px)), "pixel_p95": float(np.quantile(px, 0.95)),
                      "points": int(len(d3))}
    video = video_errors(episode_files(args.demos)[args.video_first: args.video_first + args.video_count], args.seed)
    record = {"demos": str(args.demos), "episodes": len(files), "seed": args.seed, "cases": rows, "video": video,
              "image_size": list(read_episode(files[0]).frames["rgb"].shape[1:3]),
              "seconds": time.time() - start, **provenance(["python", *sys.argv])}
    write_json(args.out, record)
    lines = ["| injected error | 3D median (p95), mm | pixels median (p95) |", "| --- | --- | --- |"]
    lines += [f"| {case} | {r['3d_median_mm']:.2f} ({r['3d_p95_mm']:.2f}) | {r['pixel_median']:.2f} "
              f"({r['pixel_p95']:.2f}) |" for case, r in rows.items()]
    v = video
    lines += ["", "| path (c): points tracked in the video | 3D median (p90), mm | alive at the end |",
              "| --- | --- | --- |",
              f"| tracked | {v['tracked_median_mm']:.1f} ({v['tracked_p90_mm']:.1f}) | {v['alive_at_end']:.2f} |",
              f"| left where they start | {v['static_median_mm']:.1f} ({v['static_p90_mm']:.1f}) | |"]
    print("\n".join(lines))
    print(f"saved {args.out}")


if __name__ == "__main__":
    main()
