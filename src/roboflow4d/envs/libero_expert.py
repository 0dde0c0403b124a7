"""A scripted pick-and-place expert for LIBERO from privileged simulator state (object poses, OSC control).

The official LIBERO demonstrations are human teleoperation and cannot be downloaded here; this expert makes
demonstrations of the pick-and-place tasks ("pick up the X and place it in/on the Y": all of LIBERO-Object
and most of LIBERO-Spatial). It reads the two objects of interest of the task (``obj_of_interest``: the one to
move, then the target), and runs a fixed sequence of waypoints with a proportional controller on the grip
site: above the object, down to the grasp, close, lift, above the target, down, open, up. The grasp closes
across the object's narrower horizontal side (the gripper turns about the vertical to match it).

In clutter the hand can meet a neighbouring object on the way down; :data:`GRASP_VARIANTS` are the grasps that
a collection tries in turn (the same start, replayed), keeping the first that succeeds. It is an expert for
making data, not a baseline: it sees the true object poses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from roboflow4d.envs.libero import LiberoScene
from roboflow4d.errors import RoboFlow4DError

OPEN, CLOSE = -1.0, 1.0
MAX_GRASP_WIDTH = 0.07  # metres: wider objects are held by the rim (the Panda opens to 0.08)
POS_SCALE = 0.05  # metres per unit action (OSC_POSE output_max)
ROT_SCALE = 0.5  # radians per unit action


@dataclass(frozen=True)
class ExpertConfig:
    hover: float = 0.10  # metres above the grasp point before descending
    lift: float = 0.18  # metres above the grasp point to carry at
    place_height: float = 0.06  # metres above the target's top to release at
    grasp_depth: float = 0.035  # how far below the object's top the grip site goes (at most to its centre)
    min_grasp_height: float = 0.015  # ...and at least this far above its bottom (fingertips clear the floor)
    tolerance: float = 0.008  # metres: a waypoint is reached
    gain: float = 1.5
    close_steps: int = 12
    open_steps: int = 10
    max_waypoint_steps: int = 80
    settle_after_success: int = 0  # extra no-op steps recorded after the task's success
    yaw_offset: float = 0.0  # radians added to the grasp's turn (pi/2: close across the wide side instead)
    grasp_shift: float = 0.0  # metres along the closing direction (room for the hand beside a neighbour)
    rim_inset: float = 0.012  # metres inside the rim that a rim grasp closes on (the wall's middle)
    rim_depth: float = 0.02  # metres below the rim's top that a rim grasp holds it


def _axis_angle(rot: np.ndarray) -> np.ndarray:
    """Rotation vector of a rotation matrix."""
    cos = np.clip((np.trace(rot) - 1) / 2, -1.0, 1.0)
    angle = np.arccos(cos)
    if angle < 1e-6:
        return np.zeros(3)
    axis = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]]) / (2 * np.sin(angle))
    return axis * angle


def _footprint_centre(points: np.ndarray) -> np.ndarray:
    """Centre of the horizontal bounding box of a point set, (2,)."""
    return (points[:, :2].max(0) + points[:, :2].min(0)) / 2


def _rot_z(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


class PickPlaceExpert:
    """Closed-loop waypoint controller; :meth:`act` gives the next 7-D action, None when it has finished."""

    def __init__(self, scene: LiberoScene, config: ExpertConfig | None = None):
        self.scene, self.config = scene, config or ExpertConfig()
        objects = list(getattr(scene.env.env, "obj_of_interest", []))
        if len(objects) != 2:
            raise RoboFlow4DError(
                f"{scene.task.env_id}: the scripted expert does pick-and-place between two objects of interest; "
                f"this task has {objects}"
            )
        self.object_name, self.target_name = objects

    # ---- privileged geometry -----------------------------------------------------------------------
    def _points(self, name: str) -> np.ndarray:
        """World corners of the bounding boxes of every geom of an object (all its bodies)."""
        sim = self.scene.sim
        mj, data = sim.model._model, sim.data._data
        obj = self.scene.env.env.objects_dict.get(name) or self.scene.env.env.fixtures_dict.get(name)
        root = sim.model.body_name2id(obj.root_body)
        bodies = {root}
        for b in range(mj.nbody):  # the object's subtree
            parent = b
            while parent not in bodies and parent != 0:
                parent = mj.body_parentid[parent]
            if parent in bodies:
                bodies.add(b)
        corners = []
        signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
        for g in np.flatnonzero(np.isin(mj.geom_bodyid, list(bodies))):
            if mj.geom_type[g] == 7 and mj.geom_dataid[g] >= 0:  # a mesh: its own vertices, exact
                m = mj.geom_dataid[g]
                local = mj.mesh_vert[mj.mesh_vertadr[m]: mj.mesh_vertadr[m] + mj.mesh_vertnum[m]]
            else:  # a primitive: the corners of its bounding box
                local = mj.geom_aabb[g, :3] + signs * mj.geom_aabb[g, 3:]
            rot = data.geom_xmat[g].reshape(3, 3)
            corners.append(local @ rot.T + data.geom_xpos[g])
        if not corners:
            raise RoboFlow4DError(f"{name} has no geoms to locate")
        return np.concatenate(corners)

    def _grasp_plan(self, pts: np.ndarray) -> tuple[np.ndarray, float]:
        """Grasp position of the grip site and the yaw of the closing direction: across the object's narrow
        side; or, for an object wider than the open gripper (a bowl), across its rim on the side facing the
        robot. ``pts``: the object's points (:meth:`_points`)."""
        top, bottom = pts[:, 2].max(), pts[:, 2].min()
        centre_xy = _footprint_centre(pts)
        xy = pts[:, :2] - centre_xy
        _, vecs = np.linalg.eigh(xy.T @ xy)
        narrow = vecs[:, 0]  # the footprint's principal axis of least spread
        width = np.ptp(xy @ narrow)
        if width > MAX_GRASP_WIDTH:
            base = self.scene.sim.data.body_xpos[self.scene.sim.model.body_name2id("robot0_base")][:2]
            towards = (base - centre_xy) / np.linalg.norm(base - centre_xy)
            rim = np.max(xy @ towards)  # the rim's distance from the centre on the robot's side
            point = centre_xy + towards * (rim - self.config.rim_inset)
            return np.array([point[0], point[1], top - self.config.rim_depth]), float(np.arctan2(*towards[::-1]))
        z = max(top - self.config.grasp_depth, (top + bottom) / 2, bottom + self.config.min_grasp_height)
        return np.array([centre_xy[0], centre_xy[1], z]), float(np.arctan2(narrow[1], narrow[0]))

    def _place_point(self) -> np.ndarray:
        pts = self._points(self.target_name)
        centre_xy = _footprint_centre(pts)
        return np.array([centre_xy[0], centre_xy[1], pts[:, 2].max()])

    # ---- control -----------------------------------------------------------------------------------
    def _tcp(self) -> tuple[np.ndarray, np.ndarray]:
        pose = self.scene.link_poses()[-1].astype(np.float64)
        return pose[:3, 3], pose[:3, :3]

    def reset(self) -> None:
        _, rot = self._tcp()
        pts = self._points(self.object_name)
        grasp, narrow_yaw = self._grasp_plan(pts)
        # Fingers close along the grip site's x axis: turn about the vertical so that it lies along the narrow
        # side, by the smaller of the two equivalent turns.
        closing = rot[:, 0]
        turn = narrow_yaw + self.config.yaw_offset - np.arctan2(closing[1], closing[0])
        turn = (turn + np.pi / 2) % np.pi - np.pi / 2
        self._grasp_rot = _rot_z(turn) @ rot
        grasp = grasp + self.config.grasp_shift * self._grasp_rot[:, 0] * np.array([1.0, 1.0, 0.0])
        self._rot = self._grasp_rot
        cfg = self.config
        held_offset = grasp[:2] - _footprint_centre(pts)  # the object's centre goes over the target
        place = self._place_point() + np.array([*held_offset, 0.0])
        carry_z = max(grasp[2] + cfg.lift, place[2] + cfg.place_height + 0.08)
        self._waypoints = [
            ("move", grasp + [0, 0, cfg.hover], OPEN),
            ("move", grasp, OPEN),
            ("hold", cfg.close_steps, CLOSE),
            ("move", np.array([grasp[0], grasp[1], carry_z]), CLOSE),
            ("move", np.array([place[0], place[1], carry_z]), CLOSE),
            ("move", place + [0, 0, cfg.place_height], CLOSE),
            ("hold", cfg.open_steps, OPEN),
            ("move", place + [0, 0, cfg.place_height + 0.1], OPEN),
        ]
        self._index, self._count = 0, 0

    def act(self) -> np.ndarray | None:
        cfg = self.config
        while self._index < len(self._waypoints):
            kind, target, gripper = self._waypoints[self._index]
            pos, rot = self._tcp()
            done = (self._count >= target) if kind == "hold" else (
                np.linalg.norm(target - pos) < cfg.tolerance or self._count >= cfg.max_waypoint_steps)
            if done:
                self._index, self._count = self._index + 1, 0
                continue
            self._count += 1
            move = np.zeros(3) if kind == "hold" else np.clip(cfg.gain * (target - pos) / POS_SCALE, -1, 1)
            turn = np.clip(cfg.gain * _axis_angle(self._rot @ rot.T) / ROT_SCALE, -1, 1)
            return np.concatenate([move, turn, [gripper]])
        return None


GRASP_VARIANTS = (ExpertConfig(), ExpertConfig(grasp_shift=0.015), ExpertConfig(grasp_shift=-0.015),
                  ExpertConfig(yaw_offset=np.pi / 2))


@dataclass
class ExpertRollout:
    actions: np.ndarray  # (T, 7)
    states: np.ndarray  # (T + 1, S) simulator states before each action, then after the last
    success: np.ndarray  # (T,) the task's success after each step

    @property
    def succeeded(self) -> bool:
        return bool(self.success.any())


def run_expert(scene: LiberoScene, *, max_steps: int, config: ExpertConfig | None = None) -> ExpertRollout:
    """Run the expert from the scene's current state (no rendering) until success, its end, or ``max_steps``."""
    expert = PickPlaceExpert(scene, config)
    expert.reset()
    actions, states, success = [], [scene.get_state()], []
    extra = -1
    for _ in range(max_steps):
        action = expert.act()
        if action is None:
            break
        ok = scene.step(action)
        actions.append(action.astype(np.float32))
        states.append(scene.get_state())
        success.append(ok)
        if ok and extra < 0:
            extra = expert.config.settle_after_success
        if extra >= 0:
            if extra == 0:
                break
            extra -= 1
    return ExpertRollout(np.array(actions, np.float32).reshape(-1, 7), np.stack(states),
                         np.array(success, dtype=bool))
