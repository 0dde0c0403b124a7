"""``roboflow4d show-flows``: a flow sample drawn on its start image beside a 3D plot of the same tracks."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from roboflow4d.data.flow_file import open_flow_file
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.fileio import atomic_path
from roboflow4d.geometry import project


def draw_flow_sample(flow_file: str | Path, index: int, out: str | Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open_flow_file(flow_file) as f:
        total = f["flow"].shape[0]
        if not 0 <= index < total:
            raise RoboFlow4DError(f"--index {index} is out of range: {flow_file} has {total} samples (0..{total - 1})")
        flow = f["flow"][index]  # (N, K, 3)
        vis = f["visibility"][index]
        episode = int(f["episode"][index])
        start = int(f["start_t"][index])
        times = f["keyframe_t"][index]
        group = f[f"episodes/{episode}"]
        image = group["rgb"][start]
        intrinsic, extrinsic = group["intrinsic"][start], group["extrinsic"][start]
        name = group.attrs["name"]
        instruction = group.attrs["instruction"]
    num_kf = flow.shape[1]
    colors = plt.cm.viridis(np.linspace(0, 1, num_kf))
    uv, _ = project(flow.reshape(-1, 3), intrinsic, extrinsic)
    uv = uv.reshape(*flow.shape[:2], 2)

    fig = plt.figure(figsize=(11, 5))
    ax = fig.add_subplot(1, 2, 1)
    ax.imshow(image)
    for n in range(flow.shape[0]):
        ax.plot(uv[n, :, 0], uv[n, :, 1], color="white", lw=0.5, alpha=0.5)
    for k in range(num_kf):
        ax.scatter(uv[:, k, 0], uv[:, k, 1], s=8, color=colors[k], edgecolors="none")
    ax.set_xlim(0, image.shape[1])
    ax.set_ylim(image.shape[0], 0)
    ax.set_title(f"{name} t={start}..{times[-1]} (visible at start {vis[:, 0].mean():.0%})", fontsize=9)
    ax.axis("off")

    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    for k in range(num_kf):
        ax3.scatter(*flow[:, k].T, s=6, color=colors[k])
    for n in range(flow.shape[0]):
        ax3.plot(*flow[n].T, color="gray", lw=0.4)
    ax3.set_xlabel("x (m)")
    ax3.set_ylabel("y (m)")
    ax3.set_zlabel("z (m)")
    ax3.set_title("3D tracks, world frame (colour: keyframe 0 -> K-1)", fontsize=9)
    fig.suptitle(f'"{instruction}"', fontsize=10)
    fig.tight_layout()
    out = Path(out)
    with atomic_path(out) as tmp:
        fig.savefig(tmp, dpi=110, format=out.suffix.lstrip(".") or "png")
    plt.close(fig)
    return out
