"""Where the time of a LIBERO control step goes on this machine: physics, and each rendering option.

    python benchmarks/libero_render.py --out outputs/bench/libero_render.json

Medians of ``--repeats`` calls after one warm-up, all in one process on libero_object/0, initial state 0, so
the rows compare with each other. The renderer flags are MuJoCo's (``mjRND_*``) and its multisampling
(``vis.quality.offsamples``); each row changes one thing from the default and puts it back.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import numpy as np

from roboflow4d.envs.libero import NOOP, WRIST_CAMERA, LiberoScene
from roboflow4d.fileio import write_json


def median_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--out", default="outputs/bench/libero_render.json")
    args = parser.parse_args()
    import mujoco

    rows = []
    scene = LiberoScene("libero_object/0", resolution=128)
    scene.reset(0)
    rows.append(("control step, no rendering", median_ms(lambda: scene.step(NOOP), args.repeats)))
    rows.append(("agentview rgb", median_ms(lambda: scene.render(depth=False, segmentation=False), args.repeats)))
    rows.append(("agentview rgb + depth", median_ms(lambda: scene.render(segmentation=False), args.repeats)))
    rows.append(("agentview rgb + depth + segmentation (a frame record)", median_ms(scene.render, args.repeats)))
    rows.append(("wrist camera rgb", median_ms(lambda: scene.render(WRIST_CAMERA, depth=False, segmentation=False),
                                              args.repeats)))
    rgb = lambda: scene.render(depth=False, segmentation=False)  # noqa: E731
    quality = scene.sim.model.vis.quality
    old = quality.offsamples
    quality.offsamples = 0
    rows.append(("agentview rgb, no multisampling", median_ms(rgb, args.repeats)))
    quality.offsamples = old
    flags = scene.sim._render_context_offscreen.scn.flags
    for name in ("mjRND_REFLECTION", "mjRND_SKYBOX", "mjRND_HAZE"):
        flag = getattr(mujoco.mjtRndFlag, name)
        before = flags[flag]
        flags[flag] = 0
        rows.append((f"agentview rgb, {name} off", median_ms(rgb, args.repeats)))
        flags[flag] = before
    scene.resolution = 64
    rows.append(("agentview rgb at 64x64", median_ms(rgb, args.repeats)))
    scene.resolution = 128
    scene.close()
    print(f"{'what':58s} ms (median of {args.repeats})")
    for name, ms in rows:
        print(f"{name:58s} {ms:8.1f}")
    write_json(args.out, {"machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.python_version()}",
                          "load_average": os.getloadavg(), "repeats": args.repeats,
                          "rows": [{"what": n, "ms": round(ms, 2)} for n, ms in rows],
                          "numpy": np.__version__})


if __name__ == "__main__":
    main()
