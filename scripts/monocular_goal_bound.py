"""How well can PickCube-v1's goal be placed in 3D from its one camera view? A bound for any predictor.

PickCube's carry ends at a goal sphere in mid-air, drawn at random in ManiSkill's prior (xy in a square on
the table, height above the cube). The camera sees the sphere at one pixel: every goal on that pixel's ray
looks the same except for the sphere's apparent size. This script draws goals from the task's own prior,
projects them with the flow file's camera, and measures the error of the best estimate, the mean of the
goals that share a pixel cell (``--pixel`` wide), alone and when the sphere's apparent diameter is also
known to within ``--size-cell`` pixels. The first number is the floor of a predictor that reads only where
the sphere is; the second shows what reading its size is worth. Each goal counts in its own cell's mean,
which makes the numbers slightly optimistic where cells hold few goals: the median goals per cell is printed.

usage: python scripts/monocular_goal_bound.py --flows data/pickg_flows.h5 [--samples 2000000] [--seed 0]
                                              [--pixel 0.25] [--size-cell 0.25 0.5 1.0] [--out FILE.json]
"""

from __future__ import annotations

import argparse

import h5py
import numpy as np

from roboflow4d.data.geometry import project
from roboflow4d.fileio import write_json


def goal_prior(samples: int, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """PickCube-v1's goal positions (S, 3) for the Panda, drawn as the task draws them, and the sphere's radius."""
    from mani_skill.envs.tasks.tabletop.pick_cube_cfgs import PICK_CUBE_CONFIGS

    cfg = PICK_CUBE_CONFIGS["panda"]
    half, (cx, cy) = cfg["cube_spawn_half_size"], cfg["cube_spawn_center"]
    xy = rng.uniform(-half, half, (samples, 2)) + np.array([cx, cy])
    z = rng.uniform(0.0, cfg["max_goal_height"], samples) + cfg["cube_half_size"]
    return np.concatenate([xy, z[:, None]], axis=1), float(cfg["goal_thresh"])


def cell_mean_error(goals: np.ndarray, keys: np.ndarray) -> tuple[np.ndarray, float]:
    """Per goal, the distance to the mean of the goals that share its cell (integer keys (S, D)); and the
    median number of goals a goal shares its cell with (itself included)."""
    _, cell = np.unique(keys, axis=0, return_inverse=True)
    cell = cell.ravel()
    counts = np.bincount(cell)
    means = np.stack([np.bincount(cell, weights=goals[:, d]) / counts for d in range(3)], axis=1)
    return np.linalg.norm(goals - means[cell], axis=1), float(np.median(counts[cell]))


def bound(flows: str, samples: int, seed: int, pixel: float, size_cells: list[float]) -> dict:
    with h5py.File(flows) as f:
        episode = f["episodes"][sorted(f["episodes"])[0]]
        intrinsic, extrinsic = episode["intrinsic"][0], episode["extrinsic"][0]
        env_id = str(f.attrs.get("env_id", ""))
    rng = np.random.default_rng(seed)
    goals, radius = goal_prior(samples, rng)
    uv, depth = project(goals.astype(np.float32), intrinsic, extrinsic)
    diameter = 2 * radius * float(intrinsic[0, 0]) / depth  # apparent, in pixels
    pixel_keys = np.floor(uv / pixel).astype(np.int64)
    alone, per_cell = cell_mean_error(goals, pixel_keys)
    result = {"flows": flows, "env_id": env_id, "samples": samples, "seed": seed, "pixel_cell": pixel,
              "apparent_diameter_px": [float(diameter.min()), float(diameter.max())],
              "pixel_only": {"mean_m": float(alone.mean()), "median_m": float(np.median(alone)),
                             "goals_per_cell": per_cell},
              "pixel_and_size": []}
    for cell in size_cells:
        keys = np.concatenate([pixel_keys, np.floor(diameter / cell).astype(np.int64)[:, None]], axis=1)
        error, per_cell = cell_mean_error(goals, keys)
        result["pixel_and_size"].append({"size_cell_px": cell, "mean_m": float(error.mean()),
                                         "median_m": float(np.median(error)), "goals_per_cell": per_cell})
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--flows", required=True, help="a PickCube-v1 flow file (for its camera)")
    parser.add_argument("--samples", type=int, default=2_000_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--pixel", type=float, default=0.25, help="pixel cell width")
    parser.add_argument("--size-cell", type=float, nargs="+", default=[0.25, 0.5, 1.0])
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    r = bound(args.flows, args.samples, args.seed, args.pixel, args.size_cell)
    lo, hi = r["apparent_diameter_px"]
    print(f"{r['samples']} goals from PickCube-v1's prior, seed {r['seed']}; the sphere looks {lo:.1f} to "
          f"{hi:.1f} px wide")
    print("| the predictor knows | mean error (cm) | median error (cm) | goals per cell (median) |")
    print("| --- | --- | --- | --- |")
    rows = [(f"the sphere's pixel (to {r['pixel_cell']} px)", r["pixel_only"])]
    rows += [(f"+ its apparent diameter (to {row['size_cell_px']} px)", row) for row in r["pixel_and_size"]]
    for name, row in rows:
        print(f"| {name} | {100 * row['mean_m']:.2f} | {100 * row['median_m']:.2f} | {row['goals_per_cell']:.0f} |")
    if args.out:
        write_json(args.out, r)


if __name__ == "__main__":
    main()
