"""A robot's kinematics from its URDF (yourdfpy): where its gripper links are for given joint positions, and
points on their meshes. This is how demonstrations recorded without a simulator get exact 3D gripper tracks:
points on the gripper links' visual meshes, moved by forward kinematics of the recorded joint positions, in
the robot's base frame (the frame of the camera calibration)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from roboflow4d.errors import RoboFlow4DError
from roboflow4d.geometry import surface_samples


class RobotModel:
    """``links``: the gripper links to track; ``tcp_link``: the tool frame whose pose is the TCP pose;
    ``joint_names``: the order of the recorded joint positions (default: the URDF's actuated joints; mimic
    joints follow their leaders, and recorded values of joints the URDF does not actuate are ignored)."""

    def __init__(self, urdf: str | Path, links: list[str], tcp_link: str, joint_names: list[str] | None = None):
        try:
            import yourdfpy
        except ImportError as err:  # pragma: no cover - a dependency
            raise RoboFlow4DError("robot kinematics need yourdfpy: pip install -e '.[lerobot]'") from err
        self.path = Path(urdf)
        if not self.path.is_file():
            raise RoboFlow4DError(f"no URDF at {self.path}: give --urdf the robot's .urdf file")
        try:
            self.urdf = yourdfpy.URDF.load(str(self.path), load_meshes=False, build_scene_graph=True)
        except Exception as err:  # a malformed file: lxml or yourdfpy errors of many kinds
            raise RoboFlow4DError(f"{self.path} is not a readable URDF ({type(err).__name__}: {err})") from err
        known = set(self.urdf.link_map)
        missing = [name for name in [*links, tcp_link] if name not in known]
        if missing:
            raise RoboFlow4DError(f"{self.path} has no link {', '.join(map(repr, missing))}; its links are "
                                  f"{', '.join(sorted(known))} (give --gripper-links and --tcp-link from them)")
        self.links, self.tcp_link = list(links), tcp_link
        self.actuated = list(self.urdf.actuated_joint_names)
        self.joint_names = list(joint_names) if joint_names else list(self.actuated)
        unknown = [j for j in self.joint_names if j not in self.urdf.joint_map]
        if unknown:
            raise RoboFlow4DError(f"{self.path} has no joint {', '.join(map(repr, unknown))}; its actuated joints "
                                  f"are {', '.join(self.actuated)}")
        absent = [j for j in self.actuated if j not in self.joint_names]
        if absent:
            raise RoboFlow4DError(f"the recorded joints lack {', '.join(absent)} of {self.path}: give --joint-names "
                                  "in the order of the recorded joint positions")

    def link_poses(self, joints: np.ndarray) -> np.ndarray:
        """(T, J) joint positions -> (T, L+1, 4, 4) base-frame poses of ``links``, then the TCP link."""
        joints = np.asarray(joints, dtype=np.float64)
        if joints.ndim != 2 or joints.shape[1] != len(self.joint_names):
            raise RoboFlow4DError(f"joint positions of shape {joints.shape}: expected (T, {len(self.joint_names)}) in "
                                  f"the order {', '.join(self.joint_names)}")
        base = self.urdf.base_link
        index = [self.joint_names.index(j) for j in self.actuated]
        out = np.empty((len(joints), len(self.links) + 1, 4, 4), np.float32)
        for t, q in enumerate(joints):
            self.urdf.update_cfg(q[index])
            for i, link in enumerate([*self.links, self.tcp_link]):
                out[t, i] = self.urdf.get_transform(frame_to=link, frame_from=base)
        return out

    def mesh_path(self, filename: str) -> Path:
        """Where a mesh named in the URDF is: ``package://PKG/rel`` in the folder PKG above the URDF (ROS's
        package layout: ``PKG/urdf/robot.urdf`` beside ``PKG/meshes``), or beside it; ``file://`` and
        relative names as they are, the latter from the URDF's folder."""
        if filename.startswith("package://"):
            package, _, relative = filename.removeprefix("package://").partition("/")
            for folder in self.path.resolve().parents:
                if folder.name == package:
                    return folder / relative
            return (self.path.parent / package / relative).resolve()
        return (self.path.parent / filename.removeprefix("file://")).resolve()

    def mesh_points(self, per_link: int, rng: np.random.Generator) -> np.ndarray:
        """(L, per_link, 3) points sampled on each link's visual meshes, in the link's frame."""
        import trimesh

        out = []
        for link in self.links:
            meshes = []
            for visual in self.urdf.link_map[link].visuals:
                mesh = visual.geometry.mesh if visual.geometry is not None else None
                if mesh is None:
                    continue
                path = self.mesh_path(mesh.filename)
                if not path.is_file():
                    raise RoboFlow4DError(f"the mesh {mesh.filename} of link {link!r} is not at {path}")
                try:
                    loaded = trimesh.load(str(path), force="mesh")
                except Exception as err:  # a format trimesh cannot read, or a broken file
                    raise RoboFlow4DError(f"cannot read the mesh {path} of link {link!r} ({type(err).__name__}: "
                                          f"{err})") from err
                if len(getattr(loaded, "faces", ())) == 0:
                    raise RoboFlow4DError(f"cannot read the mesh {path} of link {link!r}: it has no faces")
                if mesh.scale is not None:
                    loaded.apply_scale(mesh.scale)
                if visual.origin is not None:
                    loaded.apply_transform(visual.origin)
                meshes.append(loaded)
            if not meshes:
                raise RoboFlow4DError(f"link {link!r} of {self.path} has no visual mesh to put points on")
            out.append(surface_samples(trimesh.util.concatenate(meshes), per_link, rng))
        return np.stack(out)
