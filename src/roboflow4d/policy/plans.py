"""Plans of a frozen RoboFlow4D for every sample of a flow file, computed once and cached.

The cache (HDF5, written atomically) holds ``plans`` (S, N, K, 3) in metres, one per flow sample, and
records which model and flow file made it; a cache made by another model, flow file or sampler setting is
refused rather than silently reused.
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import torch
from torch.utils.data import DataLoader
from tqdm import tqdm

from roboflow4d.data.dataset import FlowDataset, collate_samples
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.fileio import atomic_path, file_digest


def _fingerprint(model_dir: Path, flow_file: Path, steps: int | None, seed: int) -> str:
    digest = file_digest(model_dir / "model.safetensors")
    return json.dumps({"model_sha256": digest, "flows": flow_file.name, "flow_bytes": flow_file.stat().st_size,
                       "steps": steps, "seed": seed}, sort_keys=True)


def cached_plans(model_dir: str | Path, flow_file: str | Path, cache: str | Path, *, steps: int | None = None,
                 seed: int = 0, batch_size: int = 64, progress: bool = True) -> np.ndarray:
    """(S, N, K, 3) plans for all samples of ``flow_file`` (train and val), from ``cache`` when it matches."""
    from roboflow4d.model.roboflow4d import RoboFlow4D

    model_dir, flow_file, cache = Path(model_dir), Path(flow_file), Path(cache)
    fingerprint = _fingerprint(model_dir, flow_file, steps, seed)
    if cache.exists():
        with h5py.File(cache, "r") as f:
            if f.attrs.get("fingerprint") != fingerprint:
                raise RoboFlow4DError(f"{cache} holds plans of another model or flow file; delete it to replan")
            return f["plans"][()]
    from roboflow4d.evaluate.flow_metrics import check_flow_settings

    model = RoboFlow4D.from_pretrained(model_dir)
    dataset = FlowDataset(flow_file, "all")
    check_flow_settings(model, dataset, model_dir, flow_file)  # e.g. a history from the episode's first frame
    loader = DataLoader(dataset, batch_size=batch_size, collate_fn=collate_samples, shuffle=False)
    g = torch.Generator().manual_seed(seed)
    out = []
    for batch in tqdm(loader, desc="plan cache", disable=not progress):
        out.append(model.plan(batch["images"], batch["instruction"], batch["query_uv"], steps=steps,
                              generator=g)[:, 0].numpy())
    plans = np.concatenate(out).astype(np.float32)
    cache.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(cache) as tmp, h5py.File(tmp, "w") as f:
        f["plans"] = plans
        f.attrs["fingerprint"] = fingerprint
        f.attrs["model"] = str(model_dir)
    return plans
