"""A robot's kinematic chain read from its URDF text, and its forward kinematics (numpy only).

Only what the robot frame needs (docs/real-rig.md, "Cameras in the robot's frame"): each joint's
``origin`` (xyz, rpy), ``axis``, ``type``, ``parent`` and ``child``. The actuated joints
(revolute, continuous, prismatic; a ``mimic`` joint is not actuated) are taken in their order
along the chain from the root; fixed joints between them are folded into the next joint's
origin. The kinematics are the URDF's: a child link's pose is its parent's times the joint's
origin times its motion (a rotation of ``q`` about ``axis``, or a slide of ``q`` along it).

No Pinocchio here (only `projkin.sim` uses it); the tests cross-check these kinematics with it.
Bad input raises ``ValueError``.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np

ACTUATED = {"revolute": "revolute", "continuous": "revolute", "prismatic": "prismatic"}
#: Joints whose name says they move a tool, not the arm: left out when the URDF has more
#: actuated joints than the model (the simulator's rule, `projkin.sim.robot`).
TOOL_JOINT_WORDS = ("finger", "gripper", "hand")


def rpy_matrix(rpy) -> np.ndarray:
    """(3, 3) rotation of URDF roll-pitch-yaw (fixed axes x, y, z: ``Rz(y) Ry(p) Rx(r)``)."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def matrix_rpy(R: np.ndarray) -> np.ndarray:
    """(3,) roll, pitch, yaw of a rotation (3, 3), the inverse of `rpy_matrix`."""
    R = np.asarray(R, dtype=float)
    pitch = np.arcsin(np.clip(-R[2, 0], -1.0, 1.0))
    if abs(np.cos(pitch)) < 1e-9:  # gimbal lock: yaw and roll share one angle; put it in roll
        return np.array([np.arctan2(-R[1, 2], R[1, 1]), pitch, 0.0])
    return np.array([np.arctan2(R[2, 1], R[2, 2]), pitch, np.arctan2(R[1, 0], R[0, 0])])


def _floats(text: str | None, default, what: str) -> np.ndarray:
    if text is None:
        return np.array(default, dtype=float)
    try:
        v = np.array([float(x) for x in text.split()])
    except ValueError:
        raise ValueError(f"{what}: expected 3 numbers, got {text!r}") from None
    if v.shape != (3,) or not np.isfinite(v).all():
        raise ValueError(f"{what}: expected 3 finite numbers, got {text!r}")
    return v


@dataclass
class _Joint:
    name: str
    type: str
    parent: str
    child: str
    origin: np.ndarray  # (4, 4) parent link → joint frame
    axis: np.ndarray  # (3,) unit, joint frame
    mimic: bool


@dataclass
class UrdfChain:
    """The arm's actuated joints in chain order, with the fixed transforms between them.

    Attributes:
        robot_name: the URDF's ``<robot name>``.
        base_link: the frame every pose is given in (the root link unless another was asked for).
        joint_names, joint_types: (n) the actuated joints ("revolute" or "prismatic").
        origins: (n, 4, 4) from the previous joint's moved frame (the base for joint 0) to this
            joint's frame: the fixed joints between them and the joint's own origin.
        axes: (n, 3) unit joint axes in their joint frames.
        links: all link names of the URDF.
        tip_link: the child link of the last actuated joint (the link the markers are fixed to).
    """

    robot_name: str
    base_link: str
    joint_names: list[str]
    joint_types: list[str]
    origins: np.ndarray
    axes: np.ndarray
    links: list[str]
    tip_link: str

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    def _check_q(self, q) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.ndim not in (1, 2) or q.shape[-1] != self.n_joints or not np.isfinite(q).all():
            raise ValueError(f"q: expected finite (..., {self.n_joints}) joint readings, got shape {q.shape}")
        return q

    def joint_frames(self, q) -> tuple[np.ndarray, np.ndarray]:
        """Poses in the base frame at ``q (S, n)`` or ``(n,)``: ``(joint frames (S, n, 4, 4), tip (S, 4, 4))``
        (a joint's frame before its own motion; the tip link after the last joint's motion)."""
        q = self._check_q(q)
        qs = np.atleast_2d(q)
        S = qs.shape[0]
        T = np.broadcast_to(np.eye(4), (S, 4, 4)).copy()
        frames = np.empty((S, self.n_joints, 4, 4))
        for i in range(self.n_joints):
            T = T @ self.origins[i]
            frames[:, i] = T
            T = T @ joint_motion(self.axes[i], qs[:, i], self.joint_types[i] == "prismatic")
        if q.ndim == 1:
            return frames[0], T[0]
        return frames, T

    def tip_poses(self, q) -> np.ndarray:
        """(S, 4, 4) base poses of the tip link at configurations ``q (S, n)``."""
        return self.joint_frames(np.atleast_2d(q))[1]

    def axis_lines(self, q) -> tuple[np.ndarray, np.ndarray]:
        """Joint axes in the base frame at ``q (n,)``: ``(points (n, 3), unit directions (n, 3))``."""
        frames, _ = self.joint_frames(np.asarray(q, dtype=float).reshape(-1))
        return frames[:, :3, 3].copy(), np.einsum("nij,nj->ni", frames[:, :3, :3], self.axes)


def joint_motion(axis: np.ndarray, q: np.ndarray, prismatic: bool) -> np.ndarray:
    """(S, 4, 4) motions of one joint about/along the unit ``axis (3,)`` at readings ``q (S,)``."""
    q = np.asarray(q, dtype=float).reshape(-1)
    M = np.broadcast_to(np.eye(4), (len(q), 4, 4)).copy()
    if prismatic:
        M[:, :3, 3] = q[:, None] * axis
        return M
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    s, c = np.sin(q)[:, None, None], np.cos(q)[:, None, None]
    M[:, :3, :3] = np.eye(3) + s * k + (1 - c) * (k @ k)
    return M


def _parse_joints(root: ET.Element) -> list[_Joint]:
    joints = []
    for el in root.findall("joint"):
        name = el.get("name") or "?"
        kind = el.get("type") or ""
        parent, child = el.find("parent"), el.find("child")
        if parent is None or child is None or not parent.get("link") or not child.get("link"):
            raise ValueError(f"joint {name!r}: needs <parent link=...> and <child link=...>")
        origin = el.find("origin")
        T = np.eye(4)
        if origin is not None:
            T[:3, :3] = rpy_matrix(_floats(origin.get("rpy"), (0, 0, 0), f"joint {name!r} origin rpy"))
            T[:3, 3] = _floats(origin.get("xyz"), (0, 0, 0), f"joint {name!r} origin xyz")
        axis_el = el.find("axis")
        axis = _floats(None if axis_el is None else axis_el.get("xyz"), (1, 0, 0), f"joint {name!r} axis")
        if kind in ACTUATED and not np.linalg.norm(axis) > 0:
            raise ValueError(f"joint {name!r}: zero axis")
        axis = axis / max(np.linalg.norm(axis), 1e-300)
        joints.append(
            _Joint(name, kind, str(parent.get("link")), str(child.get("link")), T, axis, el.find("mimic") is not None)
        )
    return joints


def parse_urdf(text: str, base_link: str | None = None, n_joints: int | None = None) -> UrdfChain:
    """The arm's chain from URDF text.

    Args:
        text: the URDF (XML).
        base_link: the frame of all poses (default: the root link); a link fixed to the root.
        n_joints: the number of joints expected (the model's); when the URDF has more actuated
            joints, those named like a tool (`TOOL_JOINT_WORDS`) are left out.

    Raises:
        ValueError: not a URDF, no single root, an unknown or moving base link, actuated joints
            that do not form one serial chain, or a number of them other than ``n_joints``.
    """
    try:
        root = ET.fromstring(text)
    except ET.ParseError as e:
        raise ValueError(f"not a URDF (XML error: {e})") from None
    if root.tag != "robot":
        raise ValueError(f"not a URDF: the root element is <{root.tag}>, expected <robot>")
    links = [str(el.get("name")) for el in root.findall("link")]
    joints = _parse_joints(root)
    by_child = {j.child: j for j in joints}
    roots = [name for name in links if name not in by_child]
    if len(roots) != 1:
        raise ValueError(f"URDF: expected one root link, found {roots or 'none'}")

    def path(link: str) -> list[_Joint]:
        """Joints from the root to ``link``, root first."""
        out: list[_Joint] = []
        seen = set()
        while link in by_child:
            if link in seen:
                raise ValueError(f"URDF: the joints form a loop at link {link!r}")
            seen.add(link)
            j = by_child[link]
            out.append(j)
            link = j.parent
        return out[::-1]

    actuated = [j for j in joints if j.type in ACTUATED and not j.mimic]
    if n_joints is not None and len(actuated) > n_joints:
        arm = [j for j in actuated if not any(w in j.name.lower() for w in TOOL_JOINT_WORDS)]
        actuated = arm if len(arm) >= n_joints else actuated
    if not actuated:
        raise ValueError("URDF: no actuated (revolute, continuous or prismatic) joint")
    actuated.sort(key=lambda j: len(path(j.child)))
    if n_joints is not None and len(actuated) != n_joints:
        raise ValueError(
            f"URDF: {len(actuated)} actuated joints ({', '.join(j.name for j in actuated)}), the model has {n_joints}"
        )
    chain = path(actuated[-1].child)
    names_on_chain = [j.name for j in chain]
    missing = [j.name for j in actuated if j.name not in names_on_chain]
    if missing:
        raise ValueError(f"URDF: actuated joints {missing} are not on the chain to {actuated[-1].child!r} (a tree)")
    act_names = {j.name for j in actuated}
    origins, T = [], np.eye(4)
    for j in chain:
        if j.type in ("floating", "planar"):
            raise ValueError(f"URDF: joint {j.name!r} is {j.type}: not supported on the arm's chain")
        if j.mimic and j.type in ACTUATED:
            raise ValueError(f"URDF: joint {j.name!r} mimics another: not supported on the arm's chain")
        T = T @ j.origin
        if j.name in act_names:
            origins.append(T)
            T = np.eye(4)
    base = roots[0] if base_link is None else base_link
    if base not in links:
        raise ValueError(f"--base-link {base!r}: no such link in the URDF (links: {', '.join(links[:12])} ...)")
    T_root_base = np.eye(4)
    for j in path(base):
        if j.type != "fixed":
            raise ValueError(
                f"--base-link {base!r}: moves with joint {j.name!r} ({j.type}); give a link fixed to the root"
            )
        T_root_base = T_root_base @ j.origin
    origins[0] = np.linalg.inv(T_root_base) @ origins[0]
    return UrdfChain(
        robot_name=str(root.get("name") or "robot"),
        base_link=base,
        joint_names=[j.name for j in actuated],
        joint_types=[ACTUATED[j.type] for j in actuated],
        origins=np.stack(origins),
        axes=np.stack([j.axis for j in actuated]),
        links=links,
        tip_link=actuated[-1].child,
    )
