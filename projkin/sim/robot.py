"""Simulated robot arms, with Pinocchio as the one source of truth for their kinematics.

``load_robot("ur5")`` (example-robot-data), ``load_robot("rx90")`` (the shipped
``assets/rx90/rx90.urdf``, a Stäubli RX90-like arm from its DH parameters),
``load_robot("random6r", rng=...)`` (a random 6R arm from random DH parameters, for testing the
method on robots it was never tuned for), every arm of example-robot-data that loads offline
(``EXAMPLE_ROBOTS``: panda, xarm7, ur3, ur10, z1, kinova, bravo7, talos_arm) and any URDF
(``robot_from_urdf(path, ee=None)``: joint types and limits from the file, the plate on the last
link of the arm).
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin

from projkin.sim.dh import check_dh, urdf_from_dh
from projkin.sim.markers import default_plate_normal

#: example-robot-data arms that load offline: our name → its loader class (iiwa is not in 5.0;
#: its ``ROBOTS["ur3"]`` is the UR5 loader, so the classes are named here).
EXAMPLE_ROBOTS = {
    "panda": "PandaLoader",
    "xarm7": "xArm7Loader",
    "ur3": "UR3Loader",
    "ur10": "UR10Loader",
    "z1": "Z1Loader",
    "kinova": "KinovaLoader",
    "bravo7": "Bravo7NoEndEffectorLoader",
    "talos_arm": "TalosArmLoader",
}
ROBOT_NAMES = ("ur5", "rx90", "random6r") + tuple(EXAMPLE_ROBOTS)
#: Joints whose name says they move a tool, not the arm: locked when loading a URDF.
TOOL_JOINT_WORDS = ("finger", "gripper", "hand")

ASSETS_DIR = Path(__file__).resolve().parents[2] / "assets"
RX90_URDF = ASSETS_DIR / "rx90" / "rx90.urdf"

_D2R = np.pi / 180.0

#: Stäubli RX90 classic DH table ``(d, a, alpha, offset)``: shoulder 0.42 m above the floor,
#: upper arm a2 = 0.45 m, forearm d4 = 0.45 m, joints 2 and 3 parallel, spherical wrist, flange
#: 0.085 m past the wrist centre. The offsets make q = 0 the arm pointing straight up ("candle"),
#: the zero of the published joint limits; positive q2, q3 lean and bend the arm towards +x.
RX90_DH = np.array(
    [
        [0.42, 0.0, -90 * _D2R, 0.0],
        [0.0, 0.45, 0.0, -90 * _D2R],
        [0.0, 0.0, 90 * _D2R, 90 * _D2R],
        [0.45, 0.0, -90 * _D2R, 0.0],
        [0.0, 0.0, 90 * _D2R, 0.0],
        [0.085, 0.0, 0.0, 0.0],
    ]
)
#: RX90 joint limits (approximately the published ones), radians.
RX90_Q_LOWER = np.array([-160.0, -137.5, -142.5, -270.0, -105.0, -270.0]) * _D2R
RX90_Q_UPPER = np.array([160.0, 137.5, 142.5, 270.0, 120.5, 270.0]) * _D2R

# Reference configurations: elbow and wrist bent, away from the elbow/wrist/shoulder
# singularities, the flange in front of the robot at a height where a camera pair sees it well.
# The tool axis points forward and joint 6 turns the default (tilted) plate to face ~20° up, so
# it faces a camera pair in front of the robot.
_RX90_Q_REFERENCE = np.array([0.2, 0.3, 1.0, 0.3, 0.5, 2.5])
_UR5_Q_REFERENCE = np.array([0.3, -1.4, 1.6, -0.4, 1.2, 0.4])


@dataclass
class SimRobot:
    """A simulated serial arm with revolute joints.

    Attributes:
        name: robot name.
        model, data: Pinocchio model and its data (``data`` is scratch space, not thread safe).
        flange_frame_id: Pinocchio frame the marker plate is bolted to.
        q_lower, q_upper: (n,) joint limits in radians.
        q_reference: (n,) a well-conditioned, well-visible configuration (elbow and wrist bent).
        visual_model, visual_data: Pinocchio visual geometry (for drawing), or None.
        collision_model: Pinocchio collision geometry, or None (not loaded by default).
        urdf_path: the URDF file, or None for a robot built in memory (see ``urdf_xml``).
        urdf_xml: the URDF text the model was built from.
        package_dirs: directories that resolve ``package://`` mesh URIs of the URDF.
        dh: (n, 4) classic DH table ``(d, a, alpha, offset)`` when the robot was built from one.
    """

    name: str
    model: pin.Model = field(repr=False)
    data: pin.Data = field(repr=False)
    flange_frame_id: int
    q_lower: np.ndarray
    q_upper: np.ndarray
    q_reference: np.ndarray
    visual_model: pin.GeometryModel | None = field(default=None, repr=False)
    visual_data: pin.GeometryData | None = field(default=None, repr=False)
    collision_model: pin.GeometryModel | None = field(default=None, repr=False)
    urdf_path: str | None = None
    urdf_xml: str = field(default="", repr=False)
    package_dirs: list[str] = field(default_factory=list)
    dh: np.ndarray | None = field(default=None, repr=False)

    @property
    def n_joints(self) -> int:
        return int(self.model.nq)

    @property
    def joint_types(self) -> list[str]:
        """ "revolute" or "prismatic" per joint (Pinocchio joint models R* / P*)."""
        return [
            "prismatic" if self.model.joints[j].shortname().startswith("JointModelP") else "revolute"
            for j in range(1, self.model.njoints)
        ]

    @property
    def flange_frame(self) -> str:
        """Name of the flange frame."""
        return str(self.model.frames[self.flange_frame_id].name)

    @property
    def joint_names(self) -> list[str]:
        return [str(n) for n in self.model.names[1:]]

    def check_q(self, q) -> np.ndarray:
        """Return ``q`` as an (n,) float array, or raise ValueError."""
        q = np.asarray(q, dtype=float)
        if q.shape != (self.n_joints,):
            raise ValueError(f"{self.name}: q must have shape ({self.n_joints},), got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError(f"{self.name}: q contains non-finite values")
        return q

    def within_limits(self, q) -> np.ndarray:
        """(...,) bool: configurations ``q (..., n)`` inside the joint limits."""
        q = np.asarray(q, dtype=float)
        return np.all((q >= self.q_lower) & (q <= self.q_upper), axis=-1)

    def T_world_flange(self, q) -> np.ndarray:
        """(4, 4) world pose of the flange at configuration ``q (n,)``."""
        q = self.check_q(q)
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.data.oMf[self.flange_frame_id].homogeneous.copy()

    def joint_placements(self, q) -> np.ndarray:
        """(n, 4, 4) world poses of the joint frames at ``q (n,)``."""
        q = self.check_q(q)
        pin.forwardKinematics(self.model, self.data, q)
        return np.stack([self.data.oMi[j].homogeneous for j in range(1, self.model.njoints)])

    def joint_axes(self, q) -> tuple[np.ndarray, np.ndarray]:
        """World axis lines of the joints at ``q (n,)``: ``(points (n, 3), unit dirs (n, 3))``."""
        T = self.joint_placements(q)
        # The angular part of a revolute joint's motion subspace is its axis in the joint frame;
        # a prismatic joint's is zero, its linear part the slide direction.
        S = [np.asarray(self.data.joints[j].S).reshape(6, -1)[:, 0] for j in range(1, self.model.njoints)]
        local = np.stack([v[3:] if np.linalg.norm(v[3:]) > 1e-12 else v[:3] for v in S])
        dirs = np.einsum("nij,nj->ni", T[:, :3, :3], local)
        return T[:, :3, 3].copy(), dirs / np.linalg.norm(dirs, axis=1, keepdims=True)

    def link_placements(self, q) -> dict[str, np.ndarray]:
        """World poses ``{link name: (4, 4)}`` of every body frame (URDF link) at ``q (n,)``.

        Keys are the URDF link names, so a URDF viewer can place each link's visuals.
        """
        q = self.check_q(q)
        pin.framesForwardKinematics(self.model, self.data, q)
        return {
            str(f.name): self.data.oMf[i].homogeneous.copy()
            for i, f in enumerate(self.model.frames)
            if f.type == pin.FrameType.BODY
        }

    def geometry_placements(self, q) -> dict[str, np.ndarray]:
        """World poses ``{visual geometry name: (4, 4)}`` at ``q (n,)`` (empty without visuals)."""
        q = self.check_q(q)
        if self.visual_model is None:
            return {}
        if self.visual_data is None:
            self.visual_data = pin.GeometryData(self.visual_model)
        pin.forwardKinematics(self.model, self.data, q)
        pin.updateGeometryPlacements(self.model, self.data, self.visual_model, self.visual_data)
        return {
            str(g.name): self.visual_data.oMg[i].homogeneous.copy()
            for i, g in enumerate(self.visual_model.geometryObjects)
        }

    def flange_jacobian(self, q) -> np.ndarray:
        """(6, n) flange Jacobian (linear; angular) in the world-aligned frame at the flange."""
        q = self.check_q(q)
        return pin.computeFrameJacobian(
            self.model, self.data, q, self.flange_frame_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        ).copy()


def load_robot(name: str, rng: np.random.Generator | None = None) -> SimRobot:
    """Load a simulated robot by name.

    Args:
        name: ``"ur5"``, ``"rx90"`` or ``"random6r"``.
        rng: random generator for ``"random6r"`` (a fresh one when None); ignored otherwise.

    Returns:
        A SimRobot with its own Pinocchio data.
    """
    if not isinstance(name, str) or name.lower() not in ROBOT_NAMES:
        raise ValueError(f"unknown robot {name!r}: valid names are {', '.join(ROBOT_NAMES)}")
    name = name.lower()
    if name == "ur5":
        return _load_ur5()
    if name == "rx90":
        return _load_rx90()
    if name in EXAMPLE_ROBOTS:
        return _load_example_robot(name)
    return random_6r(np.random.default_rng() if rng is None else rng)


def _continuous_to_revolute(xml: str) -> str:
    """URDF text with continuous joints made revolute over ±π (Pinocchio gives continuous joints
    two coordinates (cos, sin); joint readings are one angle per joint)."""
    import xml.etree.ElementTree as ET

    root = ET.fromstring(xml)
    changed = False
    for j in root.findall("joint"):
        if j.get("type") != "continuous":
            continue
        j.set("type", "revolute")
        lim = j.find("limit")
        if lim is None:
            lim = ET.SubElement(j, "limit", {"effort": "100", "velocity": "2"})
        lim.set("lower", f"{-np.pi:.9f}")
        lim.set("upper", f"{np.pi:.9f}")
        changed = True
    return ET.tostring(root, encoding="unicode") if changed else xml


def _arm_chain(model: pin.Model, ee: str | None) -> tuple[list[int], str]:
    """Joint ids of the arm (root → end link) and the end link's frame name.

    With ``ee`` the chain is the path from the root to that frame. Without, it follows from the
    root the child joints that lead to the most movable joints, leaving out tool joints (names
    with ``TOOL_JOINT_WORDS``), and ends at the child link of the last joint taken.
    """
    if ee is not None:
        if not model.existFrame(ee):
            links = [str(f.name) for f in model.frames if f.type == pin.FrameType.BODY]
            raise ValueError(f"--ee {ee!r}: no such link; links: {', '.join(links)}")
        j = model.frames[model.getFrameId(ee)].parentJoint
        chain = []
        while j > 0:
            chain.append(j)
            j = model.parents[j]
        return chain[::-1], ee
    tool = [any(w in str(model.names[j]).lower() for w in TOOL_JOINT_WORDS) for j in range(model.njoints)]
    children: dict[int, list[int]] = {}
    for j in range(1, model.njoints):
        if not tool[j]:
            children.setdefault(model.parents[j], []).append(j)

    def depth(j):
        return 1 + max((depth(c) for c in children.get(j, [])), default=0)

    chain, j = [], 0
    while children.get(j):
        j = max(children[j], key=depth)
        chain.append(j)
    if not chain:
        raise ValueError("the URDF has no movable joint")
    body = [f for f in model.frames if f.type == pin.FrameType.BODY and f.parentJoint == chain[-1]]
    return chain, str(body[0].name) if body else str(model.names[chain[-1]])


def robot_from_urdf(
    urdf_path,
    ee: str | None = None,
    name: str | None = None,
    package_dirs: list[str] | None = None,
    visuals: bool = True,
    q_reference=None,
    rng: np.random.Generator | None = None,
) -> SimRobot:
    """A SimRobot from any URDF: joint types and limits from the file, the plate on the last link.

    Args:
        urdf_path: the URDF file.
        ee: the link the marker plate is bolted to (default: the last link of the arm, see
            `_arm_chain`); joints not on the path to it (grippers, other branches) are locked.
        name: robot name (default: the file's stem).
        package_dirs: directories that resolve ``package://`` mesh URIs (default: the file's
            folder and its parents up to four levels).
        visuals: load the visual meshes (for drawing; slow for some robots).
        q_reference: (n,) the reference configuration (default: searched, `find_reference`).
        rng: generator of that search (default: seed 0, so a robot loads the same every time).
    """
    path = Path(urdf_path)
    if not path.is_file():
        raise ValueError(f"{urdf_path}: no such URDF file")
    name = name or path.stem
    if package_dirs is None:
        package_dirs = [str(d) for d in list(path.resolve().parents)[:5]]
    xml, model, visual = _build_urdf(str(path.resolve()), tuple(package_dirs), bool(visuals))
    model = model.copy()
    visual = None if visual is None else visual.copy()
    chain, flange = _arm_chain(model, ee)
    lock = [j for j in range(1, model.njoints) if j not in chain]
    if lock:
        if visual is not None:
            model, visual = pin.buildReducedModel(model, visual, lock, pin.neutral(model))
        else:
            model = pin.buildReducedModel(model, lock, pin.neutral(model))
    if model.nq != model.nv:
        raise ValueError(
            f"{urdf_path}: joints with more than one coordinate (floating, planar, spherical) are not supported"
        )
    robot = _make(
        name,
        model,
        visual,
        None,
        flange,
        np.zeros(model.nq),
        urdf_path=str(path),
        urdf_xml=xml,
        package_dirs=list(package_dirs),
    )
    # Unbounded or huge limits: one turn each way.
    big = ~np.isfinite(robot.q_lower) | ~np.isfinite(robot.q_upper) | (robot.q_upper - robot.q_lower > 4 * np.pi)
    robot.q_lower[big], robot.q_upper[big] = -np.pi, np.pi
    robot.q_reference = (
        find_reference(robot, np.random.default_rng(0) if rng is None else rng)
        if q_reference is None
        else robot.check_q(q_reference)
    )
    return robot


@functools.lru_cache(maxsize=16)
def _build_urdf(path: str, package_dirs: tuple[str, ...], visuals: bool):
    # Mesh loading dominates (seconds for some arms): parse once, hand out copies.
    xml = _continuous_to_revolute(Path(path).read_text())
    try:
        model = pin.buildModelFromXML(xml)
    except Exception as exc:  # Pinocchio raises plain RuntimeErrors on bad URDFs
        raise ValueError(f"{path}: not a URDF Pinocchio can read: {exc}") from None
    visual = None
    if visuals:
        try:
            visual = pin.buildGeomFromUrdfString(model, xml, pin.GeometryType.VISUAL, package_dirs=list(package_dirs))
        except Exception:  # missing meshes: a robot without visuals still simulates
            visual = None
    return xml, model, visual


def find_reference(robot: SimRobot, rng: np.random.Generator, n_samples: int = 400) -> np.ndarray:
    """A well-conditioned reference configuration in front of and above the base.

    Draws configurations within the limits (revolute joints within ±1.5 rad of their range's
    middle) and keeps the one with the best-conditioned flange Jacobian among those with the
    flange away from the base axis and above the base, the tool not pointing back at the base;
    then turns the last joint so the plate faces up (`_face_up`).
    """
    lo, hi = robot.q_lower, robot.q_upper
    mid = 0.5 * (lo + hi)
    pris = np.array([t == "prismatic" for t in robot.joint_types])
    half = np.where(pris, 0.25 * (hi - lo), np.minimum(0.5 * (hi - lo), 1.5))  # slides: mid-stroke
    qs = mid + rng.uniform(-1.0, 1.0, (n_samples, robot.n_joints)) * half
    reach = max(np.linalg.norm(robot.T_world_flange(q)[:3, 3]) for q in qs[:20])
    best, best_score = None, np.inf
    for q in qs:
        T = robot.T_world_flange(q)
        p, tool = T[:3, 3], T[:3, 2]
        if p[2] < 0.15 * reach or np.hypot(p[0], p[1]) < 0.3 * reach or tool[:2] @ p[:2] < 0:
            continue
        s = np.linalg.svd(robot.flange_jacobian(q), compute_uv=False)[: min(6, robot.n_joints)]
        score = s[0] / max(s[-1], 1e-12)
        if score < best_score:
            best, best_score = q, score
    if best is None:
        best = mid
    return _face_up(robot, best) if not pris[-1] else best


@functools.cache
def _example_urdf(loader_name: str) -> str:
    # The file only: constructing the loader would build the robot with its meshes (seconds).
    from example_robot_data import robots_loader as rl

    L = getattr(rl, loader_name)
    sub = os.path.join(L.path, L.urdf_subpath, L.urdf_filename)
    path = os.path.normpath(os.path.join(rl.getModelPath(sub), sub))
    if not os.path.isfile(path):
        raise ValueError(f"{path}: not found")
    return path


def _load_example_robot(name: str) -> SimRobot:
    try:
        path = _example_urdf(EXAMPLE_ROBOTS[name])
    except Exception as exc:
        raise ValueError(f"robot {name!r}: example-robot-data cannot load it offline: {exc}") from None
    # .../share/example-robot-data/robots/<pkg>/urdf/x.urdf; URIs package://example-robot-data/...
    parents = Path(path).parents
    return robot_from_urdf(path, name=name, package_dirs=[str(parents[4]), str(parents[2])])


def robot_from_dh(name: str, dh, q_lower, q_upper, q_reference, *, urdf_path=None) -> SimRobot:
    """Build a SimRobot from a classic DH table (via the URDF that ``urdf_from_dh`` writes).

    Args:
        dh: (n, 4) DH table ``(d, a, alpha, offset)``.
        q_lower, q_upper, q_reference: (n,) radians.
        urdf_path: read the model from this file instead of generating the URDF text.
    """
    dh = check_dh(dh)
    if urdf_path is not None:
        xml = Path(urdf_path).read_text()
    else:
        xml = urdf_from_dh(name, dh, q_lower, q_upper)
    model = pin.buildModelFromXML(xml)
    if model.nq != dh.shape[0]:
        raise ValueError(f"{name}: URDF has {model.nq} joints, DH table {dh.shape[0]}")
    visual = pin.buildGeomFromUrdfString(model, xml, pin.GeometryType.VISUAL)
    return _make(
        name,
        model,
        visual,
        None,
        "flange",
        q_reference,
        urdf_path=None if urdf_path is None else str(urdf_path),
        urdf_xml=xml,
        package_dirs=[],
        dh=dh,
    )


def random_6r(rng: np.random.Generator, max_tries: int = 200) -> SimRobot:
    """A random 6R arm from random DH parameters.

    Joint 1 is vertical; every link has one length (a or d) of 0.2–0.45 m, the last ones are
    shorter (a wrist-like end), link twists are 30–90° so consecutive axes are never parallel,
    and the flange sits 0.06–0.12 m past joint 6. The reference configuration is drawn until
    the flange Jacobian is well conditioned and the flange is in front of and above the base.
    """
    if not isinstance(rng, np.random.Generator):
        raise ValueError("rng must be a numpy.random.Generator")
    n = 6
    dh = np.zeros((n, 4))
    dh[0] = [rng.uniform(0.3, 0.45), rng.uniform(0.0, 0.15), -np.pi / 2, 0.0]
    for i in range(1, n - 1):
        scale = 1.0 if i < 3 else 0.4  # shoulder/elbow long, wrist short
        length = scale * rng.uniform(0.2, 0.45)
        # Put the main length on a or d at random, with a small other component.
        if rng.random() < 0.6:
            a, d = length, scale * rng.uniform(-0.08, 0.08)
        else:
            a, d = scale * rng.uniform(0.0, 0.08), length
        alpha = rng.choice([-1.0, 1.0]) * rng.uniform(30, 90) * _D2R
        dh[i] = [d, a, alpha, rng.uniform(-np.pi, np.pi)]
    dh[n - 1] = [rng.uniform(0.06, 0.12), 0.0, 0.0, 0.0]
    lim = np.full(n, 170 * _D2R)
    robot = robot_from_dh("random6r", dh, -lim, lim, np.zeros(n))
    best, best_score = None, np.inf
    for _ in range(max_tries):
        q = rng.uniform(-1.5, 1.5, n)
        T = robot.T_world_flange(q)
        p, tool = T[:3, 3], T[:3, 2]
        radial = np.hypot(p[0], p[1])
        # In front of and above the base, the tool axis not steep and pointing outwards, so
        # the plate can face a camera pair standing in front of the robot.
        if p[2] < 0.2 or radial < 0.3 or abs(tool[2]) > 0.6 or tool[:2] @ p[:2] < 0:
            continue
        s = np.linalg.svd(robot.flange_jacobian(q), compute_uv=False)
        score = s[0] / s[-1]
        if score < best_score:
            best, best_score = q, score
        if score < 30:
            break
    if best is None:
        raise RuntimeError("random_6r: found no reference configuration (try another rng)")
    robot.q_reference = _face_up(robot, best)
    return robot


def _face_up(robot: SimRobot, q, target_z: float = 0.3) -> np.ndarray:
    """``q`` with the last joint turned so the default plate's normal rises ``target_z``.

    Joint 6 does not move the flange origin, so this keeps the reference's conditioning and
    makes the plate face a camera pair in front of and above it.
    """
    normal = default_plate_normal()
    grid = np.linspace(robot.q_lower[-1], robot.q_upper[-1], 145)
    qs = np.tile(q, (grid.size, 1))
    qs[:, -1] = grid
    n_z = np.array([robot.T_world_flange(qk)[2, :3] @ normal for qk in qs])
    return qs[np.argmin(np.abs(n_z - target_z))]


def _make(name, model, visual, collision, flange, q_reference, **kw) -> SimRobot:
    if not model.existFrame(flange):
        raise ValueError(f"{name}: no frame {flange!r} in the model")
    q_reference = np.asarray(q_reference, dtype=float)
    return SimRobot(
        name=name,
        model=model,
        data=model.createData(),
        flange_frame_id=int(model.getFrameId(flange)),
        q_lower=np.array(model.lowerPositionLimit, dtype=float),
        q_upper=np.array(model.upperPositionLimit, dtype=float),
        q_reference=q_reference.copy(),
        visual_model=visual,
        visual_data=None if visual is None else pin.GeometryData(visual),
        collision_model=collision,
        **kw,
    )


@functools.cache
def _parse_urdf(urdf_path: str, package_dirs: tuple[str, ...]):
    # Mesh loading dominates (~0.4 s for the UR5): parse once, hand out copies.
    model = pin.buildModelFromUrdf(urdf_path)
    visual = pin.buildGeomFromUrdf(model, urdf_path, pin.GeometryType.VISUAL, package_dirs=list(package_dirs))
    return model, visual


def _load_ur5() -> SimRobot:
    from example_robot_data.robots_loader import UR5Loader, getModelPath

    sub = os.path.join(UR5Loader.path, UR5Loader.urdf_subpath, UR5Loader.urdf_filename)
    model_path = getModelPath(sub)
    urdf = os.path.normpath(os.path.join(model_path, sub))
    package_dirs = (os.path.normpath(os.path.join(model_path, "..", "..")),)
    model, visual = _parse_urdf(urdf, package_dirs)
    model, visual = model.copy(), visual.copy()
    if model.nq != 6:  # keep only the 6 arm joints, should the URDF ever grow grippers
        keep = [
            model.getJointId(n)
            for n in (
                "shoulder_pan_joint",
                "shoulder_lift_joint",
                "elbow_joint",
                "wrist_1_joint",
                "wrist_2_joint",
                "wrist_3_joint",
            )
        ]
        lock = [j for j in range(1, model.njoints) if j not in keep]
        model, visual = pin.buildReducedModel(model, visual, lock, pin.neutral(model))
    return _make(
        "ur5",
        model,
        visual,
        None,
        "tool0",
        _UR5_Q_REFERENCE,
        urdf_path=urdf,
        urdf_xml=Path(urdf).read_text(),
        package_dirs=list(package_dirs),
    )


def _load_rx90() -> SimRobot:
    # An installed (non-editable) package has no assets/: the URDF text is regenerated from the
    # same DH table then, so the model is identical.
    path = RX90_URDF if RX90_URDF.is_file() else None
    return robot_from_dh("rx90", RX90_DH, RX90_Q_LOWER, RX90_Q_UPPER, _RX90_Q_REFERENCE, urdf_path=path)
