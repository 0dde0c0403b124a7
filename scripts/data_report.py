"""Print the markdown table of docs/results/data.md from demo folders and their flow files.

usage: python scripts/data_report.py DEMO_DIR:FLOW_FILE [DEMO_DIR:FLOW_FILE ...]
"""

from __future__ import annotations

import json
import sys
from collections import Counter
from pathlib import Path

import h5py
import numpy as np


def row(demo_dir: Path, flow_file: Path) -> str:
    manifest = json.loads((demo_dir / "collect.json").read_text())
    kept, failed = manifest["kept"], manifest["failed_plan"] + manifest["failed_replay"]
    tried = sorted(kept + failed)
    first100 = sum(1 for s in kept if s < 100)
    demo_mb = sum(p.stat().st_size for p in demo_dir.glob("episode_*.h5")) / 2**20
    with h5py.File(flow_file) as f:
        num_eps = len(f["episode_names"])
        segs = Counter(len(json.loads(f[f"episodes/{i}"].attrs["segments"])) for i in range(num_eps))
        steps = [f[f"episodes/{i}/rgb"].shape[0] - 1 for i in range(num_eps)]
        samples, split = f["flow"].shape[0], f["split"][()]
        config = json.loads(f.attrs["config"])
    seg_text = ", ".join(f"{n} seg: {c}" for n, c in sorted(segs.items()))
    return (f"| {manifest['config']['env_id']} | {len(kept)} of {len(tried)} (seeds {tried[0]}..{tried[-1]}); "
            f"{first100} of seeds 0..99 | {len(manifest['failed_plan'])} / {len(manifest['failed_replay'])} | "
            f"{np.mean(steps):.0f} | {seg_text} | {samples} ({int((split == 0).sum())} / {int(split.sum())}) | "
            f"{manifest['seconds'] / 60:.1f} | {demo_mb:.0f} | {flow_file.stat().st_size / 2**20:.0f} "
            f"(N={config['num_points']}, K={config['num_keyframes']}) |")


if __name__ == "__main__":
    print("| task | demos kept | planner / replay failures | steps per demo | segments per episode "
          "| samples (train / val) | collect min | demos MB | flows MB |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for arg in sys.argv[1:]:
        demo, flows = arg.split(":")
        print(row(Path(demo), Path(flows)))
