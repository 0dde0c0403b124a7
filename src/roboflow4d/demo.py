"""The main job on the embedded default: a few PushCube demos -> flow samples -> a picture of one flow."""

from __future__ import annotations

from pathlib import Path

from roboflow4d.config import CollectConfig, FlowConfig
from roboflow4d.data.collect import collect
from roboflow4d.data.flows import make_flows
from roboflow4d.viz.flows import draw_flow_sample


def run_demo(out: Path, num_demos: int = 3, env_id: str = "PushCube-v1") -> dict[str, Path]:
    demos = out / "demos" / env_id
    flows = out / "flows.h5"
    picture = out / "flows.png"
    print(f"[1/3] collecting {num_demos} {env_id} demonstrations (motion planner + rendered replay)")
    print("      " + collect(CollectConfig(env_id=env_id, num_demos=num_demos), demos).summary())
    print("[2/3] tracking gripper points and cutting goal-oriented flow samples")
    print("      " + make_flows([demos], flows, FlowConfig()).summary())
    print("[3/3] drawing the first flow sample")
    draw_flow_sample(flows, 0, picture)
    print(f"\ndemos:   {demos}\nflows:   {flows}\npicture: {picture}")
    return {"demos": demos, "flows": flows, "picture": picture}
