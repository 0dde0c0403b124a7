"""A scripted expert for LIBERO from privileged simulator state (object poses, joint states, OSC control).

The official LIBERO demonstrations are human teleoperation and cannot be downloaded here; this expert makes
demonstrations instead. A task is read off its BDDL goal as steps (:func:`roboflow4d.envs.libero_tasks.task_steps`:
place, push, open, close, turn on, turn off), done one after another; each step's waypoints are planned when
it starts, from the poses of that moment, and run with a proportional controller on the grip site:

- **place** X on / in Y (an object, or a region: a burner, a drawer's inside, the cabinet's top): above X,
  down to the grasp, close, lift, over Y, down, open, up. The grasp closes across X's narrower horizontal side
  (the hand turns about the vertical to match it); an object wider than the open gripper is held by its rim
  (a bowl: on the side where the hand meets least, the robot's first) or its handle (a moka pot). Onto an
  object, X's centre goes over Y's; into a region, X's origin goes to a free spot of it (off its centre when
  a second object goes there later, so that both fit), an elongated X turned along a narrow region.
  Something under an overhang is carried out from under it before it rises.
- **push** X to a region is done as a placement onto it. LIBERO's one pushed object, a plate, sits 0.7 m out,
  where the arm cannot reach the table's height on its far side to push it (the elbow is straight), and its
  collision shape is one convex disk, so fingers cannot push its rim from inside either; held by the rim it
  is lifted and set down on the region, which often slips (the record gives the rate).
- **open** a drawer: the hand turns to point into the drawer, its fingers closing vertically (tipped down
  where its body would meet what stands in front of the cabinet), grasps the handle (the drawer's part that
  stands out furthest along the way it opens), pulls it out along its slide and lets go. **close** a drawer:
  the closed hand, pointing in the same way, pushes the handle back in.
- **turn on / off** a stove: the hand grasps the knob's grip above its hinge and turns about the vertical.

In clutter the hand can meet a neighbouring object on the way down; :data:`GRASP_VARIANTS` are the grasps that
a collection tries in turn (the same start, replayed), keeping the first that succeeds. It is an expert for
making data, not a baseline: it sees the true poses. A step it has no skill for (a hinged door) is refused
with an error that names it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from roboflow4d.envs.libero import LiberoScene
from roboflow4d.envs.libero_tasks import CLOSE, OPEN, PLACE, PUSH, TURN_OFF, TURN_ON, Step, task_steps
from roboflow4d.errors import RoboFlow4DError

OPENED, CLOSED = -1.0, 1.0  # the gripper action: open, close
MAX_GRASP_WIDTH = 0.07  # metres: wider objects are held by the rim (the Panda opens to 0.08)
POS_SCALE = 0.05  # metres per unit action (OSC_POSE output_max)
ROT_SCALE = 0.5  # radians per unit action
# the open hand's body above its fingertips (metres): half its extent along and across the closing direction,
# and the heights above the grip site it spans (the fingers below are left out: they straddle what they grasp)
HAND_HALF = (0.11, 0.035)
HAND_ABOVE = (0.05, 0.16)
TALL = 0.08  # metres: a wide object taller than this is not a bowl; it may have a handle (:meth:`TaskExpert._handle`)
HANDLE_FROM = 0.6  # the outer part of a footprint's long axis, as a share of its half-extent on that side
HANDLE_THICKNESS = 0.03  # metres: a handle is at most this thick across (and at least this tall)
ELONGATED = 1.5  # a region or footprint this many times longer than wide has a long side to align
# spots of a region tried for a placement, in halves of its half extents: its centre first
FREE_SPOTS = ((0, 0), (1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1))
# where the first of two objects going into one region goes (off its centre, on a diagonal, so that the
# second finds room on the other side: two cans side by side do not fit across a basket), and where the
# second may go
SHARED_SPOTS = ((0.7, 0.7), (0.7, -0.7), (-0.7, 0.7), (-0.7, -0.7))
# how far below the horizontal the hand may point into a drawer (radians): the least tipped of those whose body
# meets least of what stands in front of the cabinet (a plate on the table below the handle); the pads then
# close on the bar across a tilted line
DRAWER_PITCHES = (0.0, 0.35, 0.6)
# how far the hand may lean (radians, about the horizontal across its closing direction, either way) to grasp
# an object under an overhang (a bowl beside an open drawer), in the grasp variant that leans: the lean whose
# body meets least
UNDER_LEANS = (0.35, -0.35, 0.6, -0.6)
RIM_TURNS = (0.0, np.pi / 4, -np.pi / 4, np.pi / 2, -np.pi / 2)  # sides of a rim grasp tried, from the robot's
ROT_TOLERANCE = 0.05  # radians: a waypoint's orientation is reached
VIA_LOOSENESS = 3.0  # a via point's tolerances are this many times a waypoint's (2.4 cm, 0.15 rad)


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
    lean: bool = False  # under an overhang, the hand leans away from it (UNDER_LEANS)
    rim_inset: float = 0.012  # metres inside the rim that a rim grasp closes on (the wall's middle)
    rim_depth: float = 0.02  # metres below the rim's top that a rim grasp holds it
    handle_standoff: float = 0.10  # metres out from a drawer's handle that the hand lines up before going in
    drawer_pull: float = 0.17  # metres a drawer is pulled out (LIBERO's drawers slide 0.16 and are open beyond 0.14)
    retreat: float = 0.15  # metres the hand comes back towards the robot after a drawer, before going home
    knob_turn: float = 1.2  # radians a stove knob is turned (on beyond 0.5, the hinge stops at 2.1)


@dataclass(frozen=True)
class Move:
    """Go to ``pos`` (and turn to ``rot``, when given) with the gripper command ``gripper``; a ``via`` point
    is passed within a looser tolerance (where the next waypoint corrects what is left)."""

    pos: np.ndarray
    gripper: float
    rot: np.ndarray | None = None
    via: bool = False


@dataclass(frozen=True)
class Hold:
    """Stay for ``steps`` control steps with the gripper command ``gripper`` (to close or open it)."""

    steps: int
    gripper: float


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


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix of ``angle`` radians about ``axis`` (Rodrigues)."""
    k = _unit(np.asarray(axis, dtype=np.float64))
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross


def _overlap(obstacles: tuple[np.ndarray, np.ndarray], lo: np.ndarray, hi: np.ndarray) -> float:
    """Volume (cubic metres) of the box ``lo``-``hi`` that the bounding boxes ``obstacles`` (low, high) fill."""
    low, high = obstacles
    return float(np.prod(np.clip(np.minimum(high, hi) - np.maximum(low, lo), 0.0, None), axis=1).sum())


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


class TaskExpert:
    """Closed-loop waypoint controller for a task's steps; :meth:`act` gives the next 7-D action, None when
    every step has run."""

    def __init__(self, scene: LiberoScene, config: ExpertConfig | None = None):
        self.scene, self.config = scene, config or ExpertConfig()
        self.steps = task_steps(scene.env.env.parsed_problem)
        for step in self.steps:  # a step without a skill is refused now, before anything runs
            if step.kind in (OPEN, CLOSE) and self._is_hinge(step):
                raise RoboFlow4DError(f"{scene.task.env_id}: the scripted expert cannot {step.kind} a hinged door "
                                      f"({step.subject})")

    # ---- privileged geometry -----------------------------------------------------------------------
    def _bodies(self, root: int) -> set[int]:
        """A body and every body below it."""
        mj = self.scene.sim.model._model
        bodies = {root}
        for b in range(mj.nbody):
            parent = b
            while parent not in bodies and parent != 0:
                parent = mj.body_parentid[parent]
            if parent in bodies:
                bodies.add(b)
        return bodies

    def _geom_points(self, bodies: set[int], *, solid: bool = False) -> np.ndarray:
        """World corners of the bounding boxes of the geoms of ``bodies`` (a mesh: its vertices, exact);
        ``solid``: only the geoms that collide."""
        sim = self.scene.sim
        mj, data = sim.model._model, sim.data._data
        corners = []
        signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
        for g in np.flatnonzero(np.isin(mj.geom_bodyid, list(bodies))):
            if solid and not (mj.geom_contype[g] or mj.geom_conaffinity[g]):
                continue
            if mj.geom_type[g] == 7 and mj.geom_dataid[g] >= 0:
                m = mj.geom_dataid[g]
                local = mj.mesh_vert[mj.mesh_vertadr[m]: mj.mesh_vertadr[m] + mj.mesh_vertnum[m]]
            else:  # a primitive: the corners of its bounding box
                local = mj.geom_aabb[g, :3] + signs * mj.geom_aabb[g, 3:]
            rot = data.geom_xmat[g].reshape(3, 3)
            corners.append(local @ rot.T + data.geom_xpos[g])
        return np.concatenate(corners) if corners else np.zeros((0, 3))

    def _points(self, name: str) -> np.ndarray:
        """World corners of every geom of an object or fixture (all its bodies)."""
        env = self.scene.env.env
        obj = env.objects_dict.get(name) or env.fixtures_dict.get(name)
        if obj is None:
            raise RoboFlow4DError(f"{self.scene.task.env_id}: no object or fixture named {name!r}")
        points = self._geom_points(self._bodies(self.scene.sim.model.body_name2id(obj.root_body)))
        if not len(points):
            raise RoboFlow4DError(f"{name} has no geoms to locate")
        return points

    def _is_region(self, name: str) -> bool:
        env = self.scene.env.env
        return name not in env.objects_dict and name not in env.fixtures_dict and name in env.object_sites_dict

    def _region_box(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """A region's centre and horizontal half extents in the world (its site's box, turned)."""
        data = self.scene.sim.data
        site = self.scene.env.env.object_sites_dict[name]
        rot = np.asarray(data.get_site_xmat(name)).reshape(3, 3)
        half = np.abs(rot @ np.asarray(site.size, dtype=np.float64))
        return np.asarray(data.get_site_xpos(name), dtype=np.float64).copy(), half

    def _place_point(self, target: str) -> np.ndarray:
        """Where the held object's centre goes down to: over the target's footprint centre, at its top (a
        region: the top of its own body's geoms inside it, or its centre where nothing is)."""
        if not self._is_region(target):
            pts = self._points(target)
            centre_xy = _footprint_centre(pts)
            return np.array([centre_xy[0], centre_xy[1], pts[:, 2].max()])
        centre, half = self._region_box(target)
        mj = self.scene.sim.model._model
        body = mj.site_bodyid[self.scene.sim.model.site_name2id(target)]
        pts = self._geom_points({body}, solid=True)
        inside = pts[np.all(np.abs(pts[:, :2] - centre[:2]) <= half[:2], axis=1)] if len(pts) else pts
        top = inside[:, 2].max() if len(inside) else centre[2]
        return np.array([centre[0], centre[1], top])

    def _origin(self, name: str) -> np.ndarray:
        """An object's origin, horizontally: where LIBERO's region predicates look for it."""
        env = self.scene.env.env
        return np.asarray(self.scene.sim.data.body_xpos[env.obj_body_id[name]][:2], dtype=np.float64).copy()

    def _free_spot(self, name: str, region: str, footprint: np.ndarray, *, shared: bool = False) -> np.ndarray:
        """Where in a region an object's origin goes down to (at the region's top): its centre, or where
        something already stands there (a second pot on the burner), the spot of those halfway to its edge
        where the object's footprint (``footprint``: its points about its origin) meets least of it. At the
        centre the region's own container or fixture (the caddy's walls, the burner) does not count; off it,
        its walls do. ``shared``: another object goes into the region later, so this one goes off the centre,
        to the diagonal spot (SHARED_SPOTS) where it meets least, and leaves the other side free."""
        centre, half = self._region_box(region)
        top = self._place_point(region)[2]
        inside = self._obstacles(name, self.scene.env.env.object_sites_dict[region].parent_name)  # not its own
        walls = self._obstacles(name)
        grid = SHARED_SPOTS if shared else FREE_SPOTS + SHARED_SPOTS
        spots = [centre[:2] + half[:2] * np.array([i, j]) / 2 for i, j in grid]
        met = [_overlap(inside if (i, j) == (0, 0) else walls, np.array([*(p + footprint.min(0)), top + 0.01]),
                        np.array([*(p + footprint.max(0)), top + 0.12])) for p, (i, j) in zip(spots, grid, strict=True)]
        spot = spots[int(np.argmin(met))]
        return np.array([spot[0], spot[1], top])

    def _aligning_turn(self, pts: np.ndarray, region: str) -> float:
        """The turn about the vertical (radians, the smaller way) that lays an elongated object's long side along
        a narrow region's long side; 0 when either is about as wide as it is long."""
        _, half = self._region_box(region)
        if max(half[:2]) < ELONGATED * min(half[:2]):
            return 0.0
        xy = pts[:, :2] - _footprint_centre(pts)
        spread, vecs = np.linalg.eigh(xy.T @ xy)
        if spread[1] < ELONGATED**2 * spread[0]:
            return 0.0
        turn = (0.0 if half[0] > half[1] else np.pi / 2) - np.arctan2(vecs[1, 1], vecs[0, 1])
        return float((turn + np.pi / 2) % np.pi - np.pi / 2)

    def _robot_base_xy(self) -> np.ndarray:
        return self.scene.sim.data.body_xpos[self.scene.sim.model.body_name2id("robot0_base")][:2].copy()

    def _towards_base(self, point: np.ndarray, distance: float) -> np.ndarray:
        """``point`` moved ``distance`` horizontally towards the robot's base."""
        return point + np.array([*_unit(self._robot_base_xy() - point[:2]) * distance, 0.0])

    def _obstacles(self, *names: str) -> tuple[np.ndarray, np.ndarray]:
        """World bounding boxes (low, high corners) of the solid geoms of everything but the objects ``names``,
        the robot and the floor."""
        sim = self.scene.sim
        mj, data = sim.model._model, sim.data._data
        objects = [self.scene.env.env.get_object(n) for n in names]  # None: not an object (the table)
        own = set().union(*(self._bodies(sim.model.body_name2id(o.root_body)) for o in objects if o is not None))
        robot = self._bodies(sim.model.body_name2id("robot0_base"))
        geoms = [g for g in range(mj.ngeom) if (mj.geom_contype[g] or mj.geom_conaffinity[g])
                 and mj.geom_bodyid[g] not in own | robot and mj.geom_bodyid[g] != 0]
        rot = data.geom_xmat[geoms].reshape(-1, 3, 3)
        half = np.abs(rot) @ mj.geom_aabb[geoms, 3:, None]
        centre = data.geom_xpos[geoms] + (rot @ mj.geom_aabb[geoms, :3, None])[..., 0]
        return centre - half[..., 0], centre + half[..., 0]

    def _out_from_under(self, name: str, pts: np.ndarray, rise: float) -> float:
        """How far towards the robot an object must be carried before it can rise by ``rise`` without meeting
        what is above it (0 when nothing is)."""
        low, high = self._obstacles(name)
        lo, hi = pts.min(0), pts.max(0)
        way = _unit(self._robot_base_xy() - (lo[:2] + hi[:2]) / 2)
        for out in np.arange(0.0, 0.30, 0.02):
            shift = way * out
            above = ((low[:, 2] < hi[2] + rise) & (high[:, 2] > hi[2] + 0.005)
                     & np.all(low[:, :2] < hi[:2] + shift + 0.01, axis=1)
                     & np.all(high[:, :2] > lo[:2] + shift - 0.01, axis=1))
            if not above.any():
                return float(out)
        return 0.0

    def _hand_overlap(self, obstacles: tuple[np.ndarray, np.ndarray], grasp: np.ndarray, yaw: float) -> float:
        """How much of what is around (cubic metres of bounding boxes) the open hand's body would meet, above
        fingers at ``grasp`` closing along ``yaw``: 0 where it is clear."""
        along, across = np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])
        extent = np.abs(along) * HAND_HALF[0] + np.abs(across) * HAND_HALF[1]
        lo = np.array([*(grasp[:2] - extent), grasp[2] + HAND_ABOVE[0]])
        hi = np.array([*(grasp[:2] + extent), grasp[2] + HAND_ABOVE[1]])
        return _overlap(obstacles, lo, hi)

    def _grasp_plan(self, name: str, pts: np.ndarray) -> tuple[np.ndarray, float]:
        """Grasp position of the grip site and the yaw of the closing direction: across the object's narrow
        side; or, for an object wider than the open gripper (a bowl), across its rim on the side facing the
        robot (or, where the hand would meet something there, the side nearest it where it meets least).
        ``pts``: the object's points (:meth:`_points`)."""
        top, bottom = pts[:, 2].max(), pts[:, 2].min()
        centre_xy = _footprint_centre(pts)
        xy = pts[:, :2] - centre_xy
        _, vecs = np.linalg.eigh(xy.T @ xy)
        narrow = vecs[:, 0]  # the footprint's principal axis of least spread
        width = np.ptp(xy @ narrow)
        if width > MAX_GRASP_WIDTH and top - bottom > TALL:
            handle = self._handle(xy, pts, vecs[:, 1])
            if handle is not None:
                return handle[0] + [*centre_xy, 0.0], handle[1]
        if width > MAX_GRASP_WIDTH:
            facing = float(np.arctan2(*(self._robot_base_xy() - centre_xy)[::-1]))
            rims = []  # (grasp, yaw) on each side tried, the side facing the robot first
            for yaw in facing + np.array(RIM_TURNS):
                towards = np.array([np.cos(yaw), np.sin(yaw)])
                point = centre_xy + towards * (np.max(xy @ towards) - self.config.rim_inset)  # inside the rim there
                rims.append((np.array([point[0], point[1], top - self.config.rim_depth]), float(yaw)))
            obstacles = self._obstacles(name)
            overlaps = [self._hand_overlap(obstacles, *r) for r in rims]
            return rims[int(np.argmin(overlaps))]  # the first of the least crowded
        z = max(top - self.config.grasp_depth, (top + bottom) / 2, bottom + self.config.min_grasp_height)
        return np.array([centre_xy[0], centre_xy[1], z]), float(np.arctan2(narrow[1], narrow[0]))

    @staticmethod
    def _handle(xy: np.ndarray, pts: np.ndarray, long: np.ndarray) -> tuple[np.ndarray, float] | None:
        """A handle to hold a tall, wide object by (a moka pot): a thin part standing out at one end of the
        footprint's long axis. Its grip-site position (relative to the footprint centre, horizontally) and the
        closing yaw, across it; None when neither end is thin."""
        thin = np.array([-long[1], long[0]])
        for sign in (1.0, -1.0):  # either end of the long axis
            reach = sign * (xy @ long)
            part = reach > HANDLE_FROM * reach.max()
            if part.sum() < 8 or np.ptp(xy[part] @ thin) > HANDLE_THICKNESS:
                continue
            z = pts[part, 2]
            if np.ptp(z) < HANDLE_THICKNESS:
                continue
            centre = xy[part].mean(0)
            return np.array([centre[0], centre[1], (z.max() + z.min()) / 2]), float(np.arctan2(thin[1], thin[0]))
        return None

    def _joint(self, step: Step) -> tuple[int, object]:
        """The MuJoCo id of the joint a drawer region or a knob's fixture moves, and the fixture's LIBERO object
        (its ranges)."""
        env = self.scene.env.env
        if step.subject in env.object_sites_dict:
            site = env.object_sites_dict[step.subject]
            return self.scene.sim.model.joint_name2id(site.joints[0]), env.get_object(site.parent_name)
        fixture = env.get_object(step.subject)
        mj = self.scene.sim.model._model
        bodies = self._bodies(self.scene.sim.model.body_name2id(fixture.root_body))
        moving = [j for j in range(mj.njnt) if mj.jnt_bodyid[j] in bodies and mj.jnt_type[j] in (2, 3)]
        if len(moving) != 1:
            raise RoboFlow4DError(f"{self.scene.task.env_id}: {step.subject} has {len(moving)} joints, the expert "
                                  f"can {step.kind} only a fixture with one")
        return moving[0], fixture

    def _is_hinge(self, step: Step) -> bool:
        return int(self.scene.sim.model._model.jnt_type[self._joint(step)[0]]) == 3

    # ---- control -----------------------------------------------------------------------------------
    def _tcp(self) -> tuple[np.ndarray, np.ndarray]:
        pose = self.scene.link_poses()[-1].astype(np.float64)
        return pose[:3, 3], pose[:3, :3]

    def _turned(self, rot: np.ndarray, yaw: float) -> np.ndarray:
        """``rot`` turned about the vertical so that its closing direction (x) lies along ``yaw``, by the
        smaller of the two equivalent turns."""
        turn = yaw - np.arctan2(rot[1, 0], rot[0, 0])
        return _rot_z((turn + np.pi / 2) % np.pi - np.pi / 2) @ rot

    def _place(self, step: Step) -> list:
        cfg = self.config
        pts = self._points(step.subject)
        grasp, narrow_yaw = self._grasp_plan(step.subject, pts)
        grasp_rot = self._turned(self._down, narrow_yaw + cfg.yaw_offset)
        grasp = grasp + cfg.grasp_shift * grasp_rot[:, 0] * np.array([1.0, 1.0, 0.0])
        carry_rot = grasp_rot
        if self._is_region(step.target):  # the object's origin (what LIBERO checks) onto a free spot of it
            origin = self._origin(step.subject)
            turn = self._aligning_turn(pts, step.target)  # a book turned to fit the caddy's slot
            carry_rot = _rot_z(turn) @ grasp_rot
            footprint = (pts[:, :2] - origin) @ _rot_z(turn)[:2, :2].T
            later = [s for s in self.steps[self._next + 1:] if s.kind in (PLACE, PUSH) and s.target == step.target]
            place = self._free_spot(step.subject, step.target, footprint, shared=bool(later))
            place = place + np.array([*(_rot_z(turn)[:2, :2] @ (grasp[:2] - origin)), 0.0])
        else:  # the object's centre over the target's
            place = self._place_point(step.target) + np.array([*(grasp[:2] - _footprint_centre(pts)), 0.0])
        carry_z = max(grasp[2] + cfg.lift, place[2] + cfg.place_height + 0.08)
        # under something (an open drawer above it): out from under it, towards the robot, before going up
        out = self._out_from_under(step.subject, pts, carry_z - grasp[2])
        lifted = self._towards_base(grasp + [0, 0, 0.01], out)
        above = grasp + [0, 0, cfg.hover]
        if out and cfg.lean:  # leaning away from what is above, the hand's body clears it (it levels again
            obstacles = self._obstacles(step.subject)  # on the way over)
            leans = [_rotation(grasp_rot[:, 1], lean) @ grasp_rot for lean in UNDER_LEANS]
            met = [self._swept_hand_overlap(obstacles, grasp, r, cfg.hover) for r in leans]
            grasp_rot = leans[int(np.argmin(met))]
            above = grasp - grasp_rot[:, 2] * cfg.hover  # in along the hand's own axis
        return [
            Move(above, OPENED, grasp_rot, via=True),
            Move(grasp, OPENED),
            Hold(cfg.close_steps, CLOSED),
            *([Move(grasp + [0, 0, 0.01], CLOSED), Move(lifted, CLOSED, via=True)] if out else []),
            Move(np.array([lifted[0], lifted[1], carry_z]), CLOSED, via=True),
            Move(np.array([place[0], place[1], carry_z]), CLOSED, carry_rot, via=True),
            Move(place + [0, 0, cfg.place_height], CLOSED),
            Hold(cfg.open_steps, OPENED),
            Move(place + [0, 0, cfg.place_height + 0.1], OPENED, via=True),
        ]

    def _drawer(self, step: Step) -> list:
        cfg = self.config
        j, fixture = self._joint(step)
        mj, data = self.scene.sim.model._model, self.scene.sim.data._data
        opens = min(fixture.object_properties["articulation"]["default_open_ranges"]) < 0
        axis = data.xmat[mj.jnt_bodyid[j]].reshape(3, 3) @ mj.jnt_axis[j]
        out = _unit((-axis if opens else axis)[:2])  # the way the drawer slides out, horizontal
        pts = self._geom_points({int(mj.jnt_bodyid[j])}, solid=True)
        reach = pts[:, :2] @ out
        handle = pts[reach >= reach.max() - 0.015]  # what stands out furthest: the handle's bar
        centre = np.array([*_footprint_centre(handle), (handle[:, 2].max() + handle[:, 2].min()) / 2])
        face = centre[:2] @ out  # the handle's front
        qpos = float(data.qpos[mj.jnt_qposadr[j]])
        # pointing into the drawer, the fingers closing vertically: the hand turned about the vertical so that it
        # closes along the slide, then tipped forward by a right angle (the least turn there is). Closing too:
        # pushed from above, the forearm meets the cabinet's top.
        level = self._turned(self._down, float(np.arctan2(out[1], out[0])))
        tip_axis = np.cross([0.0, 0.0, -1.0], [*-out, 0.0])
        rot = _rotation(tip_axis, np.pi / 2) @ level
        along = np.array([*out, 0.0])
        if step.kind == OPEN:
            grip = centre  # the pads either side of the bar, above and below it
            # tipped less where the horizontal hand would meet something on its way in (pointing down and in)
            obstacles = self._obstacles(fixture.name)
            turns = [_rotation(tip_axis, np.pi / 2 - pitch) @ level for pitch in DRAWER_PITCHES]
            met = [self._swept_hand_overlap(obstacles, grip, r, cfg.handle_standoff) for r in turns]
            rot = turns[int(np.argmin(met))]  # the least tipped of those that meet least
            start = grip - rot[:, 2] * cfg.handle_standoff  # out along the hand's own axis
            end = grip + along * cfg.drawer_pull
            moves = [Move(start + [0, 0, 0.05], OPENED, rot, via=True), Move(start, OPENED), Move(grip, OPENED),
                     Hold(cfg.close_steps, CLOSED), Move(end, CLOSED, via=True), Hold(cfg.open_steps, OPENED)]
            gripper = OPENED
        else:
            touch = np.array([*(centre[:2] + out * (reach.max() - face + 0.01)), centre[2]])  # fingertips on the bar
            end = touch - along * (abs(qpos) + 0.01)  # the drawer's travel out, and a little more
            start = touch + along * cfg.handle_standoff
            moves = [Hold(cfg.close_steps, CLOSED), Move(start + [0, 0, 0.05], CLOSED, rot, via=True),
                     Move(start, CLOSED), Move(touch, CLOSED), Move(end, CLOSED)]
            gripper = CLOSED
        back = end + along * 0.06
        return [
            *moves,
            Move(back, gripper, via=True),
            # back towards the robot before turning down (rising and turning out there straightens the arm, the
            # elbow at its limit, where the controller cannot bring it back), then to where the hand started:
            # the next step turns from the arm's own posture, not from a wound-up wrist
            Move(self._towards_base(back, cfg.retreat), gripper, via=True),
            Move(self._home, gripper, self._down, via=True),
        ]

    @staticmethod
    def _swept_hand_overlap(obstacles: tuple[np.ndarray, np.ndarray], grip: np.ndarray, rot: np.ndarray,
                             standoff: float) -> float:
        """What the hand's body (fingers closing along ``rot``'s x, pointing along its z) meets on its way in
        along its axis from ``standoff`` out to fingertips at ``grip`` (cubic metres of bounding boxes)."""
        behind = (-(HAND_ABOVE[1] + standoff), -HAND_ABOVE[0])  # the body's span behind the fingertips, swept
        local = np.array([[x, y, z] for x in (-HAND_HALF[0], HAND_HALF[0]) for y in (-HAND_HALF[1], HAND_HALF[1])
                          for z in behind])
        corners = grip + local @ rot.T
        return _overlap(obstacles, corners.min(0), corners.max(0))

    def _knob(self, step: Step) -> list:
        cfg = self.config
        j, _ = self._joint(step)
        mj, data = self.scene.sim.model._model, self.scene.sim.data._data
        anchor = np.asarray(data.xanchor[j], dtype=np.float64)
        pts = self._geom_points({int(mj.jnt_bodyid[j])}, solid=True)
        near = pts[np.linalg.norm(pts[:, :2] - anchor[:2], axis=1) < 0.06]
        top = near[:, 2].max()
        grip = pts[pts[:, 2] > top - 0.01]  # the grip standing up on the knob
        xy = grip[:, :2] - grip[:, :2].mean(0)
        _, vecs = np.linalg.eigh(xy.T @ xy)
        across = vecs[:, 0]  # the grip's thin side
        rot = self._turned(self._down, float(np.arctan2(across[1], across[0])))
        at = np.array([anchor[0], anchor[1], top - 0.015])
        turn = cfg.knob_turn if step.kind == TURN_ON else -cfg.knob_turn
        return [
            Move(at + [0, 0, cfg.hover], OPENED, rot, via=True),
            Move(at, OPENED),
            Hold(cfg.close_steps, CLOSED),
            Move(at, CLOSED, _rot_z(turn) @ rot),
            Hold(cfg.open_steps, OPENED),
            Move(at + [0, 0, cfg.hover], OPENED, via=True),
        ]

    def _plan(self, step: Step) -> list:
        if step.kind in (PLACE, PUSH):  # a push is a placement (see the module's doc)
            return self._place(step)
        if step.kind in (OPEN, CLOSE):
            return self._drawer(step)
        if step.kind in (TURN_ON, TURN_OFF):
            return self._knob(step)
        raise RoboFlow4DError(f"{self.scene.task.env_id}: the scripted expert has no skill for {step.kind!r}")

    def reset(self) -> None:
        self._home, self._down = self._tcp()  # the hand's start: pointing down, the orientation steps turn from
        self._rot = self._down
        self._next, self._queue, self._count = 0, [], 0

    def act(self) -> np.ndarray | None:
        cfg = self.config
        while True:
            if not self._queue:
                if self._next == len(self.steps):
                    return None
                self._queue = self._plan(self.steps[self._next])
                self._next += 1
            waypoint = self._queue[0]
            pos, rot = self._tcp()
            if isinstance(waypoint, Move) and waypoint.rot is not None:
                self._rot = waypoint.rot
            error = _axis_angle(self._rot @ rot.T)
            if isinstance(waypoint, Hold):
                done = self._count >= waypoint.steps
            else:
                loose = VIA_LOOSENESS if waypoint.via else 1.0
                done = self._count >= cfg.max_waypoint_steps or (
                    np.linalg.norm(waypoint.pos - pos) < cfg.tolerance * loose
                    and np.linalg.norm(error) < ROT_TOLERANCE * loose)
            if done:
                self._queue, self._count = self._queue[1:], 0
                continue
            self._count += 1
            move = np.zeros(3) if isinstance(waypoint, Hold) else np.clip(cfg.gain * (waypoint.pos - pos) / POS_SCALE,
                                                                           -1, 1)
            turn = np.clip(cfg.gain * error / ROT_SCALE, -1, 1)
            return np.concatenate([move, turn, [waypoint.gripper]])


GRASP_VARIANTS = (ExpertConfig(), ExpertConfig(grasp_shift=0.015), ExpertConfig(grasp_shift=-0.015),
                  ExpertConfig(yaw_offset=np.pi / 2),
                  *(ExpertConfig(lean=True, grasp_shift=shift) for shift in (0.0, 0.015, -0.015)))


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
    expert = TaskExpert(scene, config)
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
