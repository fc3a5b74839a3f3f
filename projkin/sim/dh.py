"""Denavit–Hartenberg chains: numpy forward kinematics and URDF generation.

Classic (distal) DH convention: joint ``i`` turns about ``z_{i-1}`` and

    T_{i-1,i}(q_i) = Rz(q_i + offset_i) Tz(d_i) Tx(a_i) Rx(alpha_i).

A DH table is an ``(n, 4)`` array with columns ``(d, a, alpha, offset)`` (metres, radians).
This module is pure numpy; Pinocchio reads the URDF that :func:`urdf_from_dh` writes, so the
numpy chain here is an independent check of the simulator's kinematics.
"""

from __future__ import annotations

import numpy as np

DH_COLUMNS = ("d", "a", "alpha", "offset")


def check_dh(dh) -> np.ndarray:
    """Validate a DH table and return it as an ``(n, 4)`` float array."""
    dh = np.asarray(dh, dtype=float)
    if dh.ndim != 2 or dh.shape[1] != 4 or dh.shape[0] < 1:
        raise ValueError(f"DH table must have shape (n, 4) with columns {DH_COLUMNS}, got {dh.shape}")
    if not np.all(np.isfinite(dh)):
        raise ValueError("DH table contains non-finite values")
    return dh


def dh_static(d: float, a: float, alpha: float, offset: float = 0.0) -> np.ndarray:
    """(4, 4) ``Rz(offset) Tz(d) Tx(a) Rx(alpha)``: the part of a DH link that does not move."""
    co, so = np.cos(offset), np.sin(offset)
    ca, sa = np.cos(alpha), np.sin(alpha)
    return np.array(
        [
            [co, -so * ca, so * sa, a * co],
            [so, co * ca, -co * sa, a * so],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def rot_z(theta: float) -> np.ndarray:
    """(4, 4) rotation about z by ``theta`` radians."""
    c, s = np.cos(theta), np.sin(theta)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def dh_frames(dh, q, T_base=None, T_tool=None) -> np.ndarray:
    """Frames of a DH chain.

    Args:
        dh: (n, 4) DH table ``(d, a, alpha, offset)``.
        q: (n,) joint angles in radians.
        T_base: (4, 4) world pose of frame 0, identity by default.
        T_tool: (4, 4) flange pose in frame n, identity by default.

    Returns:
        (n + 2, 4, 4) world poses of frames 0..n and of the flange (last). Joint ``i``
        (0-based) turns about the z axis of frame ``i``.
    """
    dh = check_dh(dh)
    q = np.asarray(q, dtype=float)
    if q.shape != (dh.shape[0],):
        raise ValueError(f"q must have shape ({dh.shape[0]},), got {q.shape}")
    T = np.eye(4) if T_base is None else np.asarray(T_base, dtype=float)
    frames = [T]
    for (d, a, alpha, offset), qi in zip(dh, q, strict=True):
        T = T @ rot_z(qi) @ dh_static(d, a, alpha, offset)
        frames.append(T)
    frames.append(T if T_tool is None else T @ np.asarray(T_tool, dtype=float))
    return np.stack(frames)


def matrix_to_rpy(R) -> np.ndarray:
    """(3,) URDF roll-pitch-yaw of a (3, 3) rotation, ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
    R = np.asarray(R, dtype=float)
    pitch = np.arctan2(-R[2, 0], np.hypot(R[0, 0], R[1, 0]))
    if np.hypot(R[0, 0], R[1, 0]) < 1e-9:  # gimbal lock: put everything in roll
        return np.array([np.arctan2(-R[1, 2], R[1, 1]), pitch, 0.0])
    return np.array([np.arctan2(R[2, 1], R[2, 2]), pitch, np.arctan2(R[1, 0], R[0, 0])])


def _rotation_z_to(v) -> np.ndarray:
    """(3, 3) a rotation taking the z axis to the unit vector ``v``."""
    v = np.asarray(v, dtype=float) / np.linalg.norm(v)
    z = np.array([0.0, 0.0, 1.0])
    c = float(z @ v)
    if c < -1 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])
    k = np.cross(z, v)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + K + K @ K / (1 + c)


def _fmt(x) -> str:
    return " ".join(f"{float(v):.12g}" if abs(v) > 1e-12 else "0" for v in np.ravel(x))


def _origin(T) -> str:
    return f'<origin xyz="{_fmt(T[:3, 3])}" rpy="{_fmt(matrix_to_rpy(T[:3, :3]))}"/>'


def _cylinder(p0, p1, radius: float, material: str) -> str:
    """URDF <visual> of a cylinder from p0 to p1 (link frame), or '' when degenerate."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    length = float(np.linalg.norm(p1 - p0))
    if length < 1e-6:
        return ""
    T = np.eye(4)
    T[:3, :3] = _rotation_z_to(p1 - p0)
    T[:3, 3] = (p0 + p1) / 2
    return (
        f'    <visual>{_origin(T)}<geometry><cylinder radius="{radius:.4g}" '
        f'length="{length:.6g}"/></geometry><material name="{material}"/></visual>\n'
    )


def urdf_from_dh(
    name: str,
    dh,
    q_lower,
    q_upper,
    *,
    base_name: str = "base_link",
    flange_name: str = "flange",
    link_radius: float = 0.04,
    velocity: float = 2.0,
    effort: float = 100.0,
) -> str:
    """URDF text of a revolute DH chain with simple cylinder visuals (no mesh files).

    Joint ``i`` (0-based) is ``joint{i+1}``, its child link ``link{i+1}``; the frame of
    ``link{i+1}`` is DH frame ``i`` turned by ``q_i``. A fixed joint puts ``flange_name`` at DH
    frame n. Link ``i`` draws a motor (a short cylinder on the joint axis) and the two DH
    segments (along z by d, then along x by a) that lead to the next joint.

    Args:
        name: robot name.
        dh: (n, 4) DH table ``(d, a, alpha, offset)``.
        q_lower, q_upper: (n,) joint limits in radians.
    """
    dh = check_dh(dh)
    n = dh.shape[0]
    lo = np.asarray(q_lower, dtype=float)
    hi = np.asarray(q_upper, dtype=float)
    if lo.shape != (n,) or hi.shape != (n,):
        raise ValueError(f"joint limits must have shape ({n},), got {lo.shape} and {hi.shape}")
    if np.any(lo >= hi):
        raise ValueError("every lower joint limit must be below its upper limit")
    r = float(link_radius)
    out = ['<?xml version="1.0"?>\n<!-- Generated by projkin.sim.dh.urdf_from_dh; classic DH (d, a, alpha, offset):\n']
    out += [f"     joint{i + 1}: {_fmt(row)}\n" for i, row in enumerate(dh)]
    out.append(f'-->\n<robot name="{name}">\n')
    out.append(
        '  <material name="grey"><color rgba="0.6 0.6 0.62 1"/></material>\n'
        '  <material name="orange"><color rgba="0.95 0.5 0.1 1"/></material>\n'
        '  <material name="dark"><color rgba="0.2 0.2 0.22 1"/></material>\n'
    )
    out.append(f'  <link name="{base_name}">\n{_cylinder([0, 0, 0], [0, 0, 0.05], 2.2 * r, "dark")}  </link>\n')
    parent = base_name
    T_parent_joint = np.eye(4)
    for i, (d, a, alpha, offset) in enumerate(dh):
        link = f"link{i + 1}"
        # Segment of link i: Rz(offset) Tz(d) Tx(a), drawn in the link frame (z = joint axis).
        elbow = np.array([0.0, 0.0, d])
        end = elbow + a * np.array([np.cos(offset), np.sin(offset), 0.0])
        visuals = (
            _cylinder([0, 0, -1.6 * r], [0, 0, 1.6 * r], 1.3 * r, "orange" if i % 2 == 0 else "grey")
            + _cylinder([0, 0, 0], elbow, r, "grey")
            + _cylinder(elbow, end, r, "grey")
        )
        out.append(f'  <link name="{link}">\n{visuals}  </link>\n')
        out.append(
            f'  <joint name="joint{i + 1}" type="revolute">\n'
            f'    <parent link="{parent}"/><child link="{link}"/>\n'
            f'    {_origin(T_parent_joint)}\n    <axis xyz="0 0 1"/>\n'
            f'    <limit lower="{lo[i]:.9g}" upper="{hi[i]:.9g}" '
            f'velocity="{velocity:g}" effort="{effort:g}"/>\n  </joint>\n'
        )
        parent = link
        T_parent_joint = dh_static(d, a, alpha, offset)
    out.append(f'  <link name="{flange_name}">\n{_cylinder([0, 0, -0.01], [0, 0, 0], 1.2 * r, "dark")}  </link>\n')
    out.append(
        f'  <joint name="{flange_name}_joint" type="fixed">\n'
        f'    <parent link="{parent}"/><child link="{flange_name}"/>\n'
        f"    {_origin(T_parent_joint)}\n  </joint>\n</robot>\n"
    )
    return "".join(out)
