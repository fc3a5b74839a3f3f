"""The cameras in the robot's frame written for the tools that use them (``projkin export``,
docs/interface.md): a URDF fragment, tf frames as JSON, OpenCV FileStorage YAML and ROS
``camera_calibration`` YAML. Each function returns the file's text; the command writes it.

Camera frames are OpenCV's (z forward, x right, y down), named ``<name>_optical_frame`` as in ROS
(REP 103's optical frames). Distortion is ``plumb_bob``: k1, k2, p1, p2, k3.
"""

from __future__ import annotations

import json

import numpy as np
from scipy.spatial.transform import Rotation

from projkin.geometry.urdf import matrix_rpy


def _g(v: float) -> str:
    return repr(float(v))


def _check(T: np.ndarray, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"camera {name!r}: expected a finite (4, 4) pose, got shape {T.shape}")
    return T


def urdf_fragment(base_link: str, poses: dict[str, np.ndarray]) -> str:
    """A URDF ``<robot name="projkin_cameras">`` with, per camera, a link ``<name>_optical_frame``
    and a fixed joint ``<name>_optical_joint`` from ``base_link``; ``poses``: name → camera-to-base
    (4, 4). Merge its links and joints into the robot's URDF (the base link is defined there)."""
    lines = [
        '<?xml version="1.0"?>',
        "<!-- projkin export: the cameras in the robot's frame (OpenCV optical frames: z forward, x right, y down).",
        f'     Merge the links and joints below into the robot\'s URDF; their parent is its link "{base_link}". -->',
        '<robot name="projkin_cameras">',
    ]
    for name, T in poses.items():
        T = _check(T, name)
        xyz = " ".join(_g(v) for v in T[:3, 3])
        rpy = " ".join(_g(v) for v in matrix_rpy(T[:3, :3]))
        lines += [
            f'  <link name="{name}_optical_frame"/>',
            f'  <joint name="{name}_optical_joint" type="fixed">',
            f'    <parent link="{base_link}"/>',
            f'    <child link="{name}_optical_frame"/>',
            f'    <origin xyz="{xyz}" rpy="{rpy}"/>',
            "  </joint>",
        ]
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


def tf_frames(base_link: str, poses: dict[str, np.ndarray]) -> list[dict]:
    """``[{"parent", "child", "translation": [3], "rotation_xyzw": [4]}, ...]``, one per camera."""
    out = []
    for name, T in poses.items():
        T = _check(T, name)
        q = Rotation.from_matrix(T[:3, :3]).as_quat()  # x, y, z, w
        out.append(
            {
                "parent": base_link,
                "child": f"{name}_optical_frame",
                "translation": [float(v) for v in T[:3, 3]],
                "rotation_xyzw": [float(v) for v in q],
            }
        )
    return out


def tf_json(base_link: str, poses: dict[str, np.ndarray]) -> str:
    return json.dumps(tf_frames(base_link, poses), indent=2) + "\n"


def _opencv_matrix(name: str, M: np.ndarray) -> str:
    M = np.atleast_2d(np.asarray(M, dtype=float))
    data = ", ".join(_g(v) for v in M.ravel())
    return f"{name}: !!opencv-matrix\n   rows: {M.shape[0]}\n   cols: {M.shape[1]}\n   dt: d\n   data: [ {data} ]\n"


def opencv_yaml(K: np.ndarray, coefficients: np.ndarray, image_size) -> str:
    """OpenCV FileStorage YAML (``cv2.FileStorage(path, cv2.FILE_STORAGE_READ)`` reads it):
    ``image_width``, ``image_height``, ``camera_matrix`` (3×3), ``distortion_coefficients`` (1×5)."""
    w, h = (int(v) for v in image_size)
    return (
        "%YAML:1.0\n---\n"
        f"image_width: {w}\n"
        f"image_height: {h}\n"
        + _opencv_matrix("camera_matrix", K)
        + _opencv_matrix("distortion_coefficients", np.reshape(coefficients, (1, 5)))
    )


def _ros_matrix(name: str, M: np.ndarray) -> str:
    M = np.atleast_2d(np.asarray(M, dtype=float))
    data = ", ".join(_g(v) for v in M.ravel())
    return f"{name}:\n  rows: {M.shape[0]}\n  cols: {M.shape[1]}\n  data: [{data}]\n"


def ros_yaml(name: str, K: np.ndarray, coefficients: np.ndarray, image_size) -> str:
    """ROS ``camera_calibration`` YAML (what ``camera_calibration_parsers`` reads): an unrectified
    monocular camera (rectification I, projection [K | 0]), ``plumb_bob`` distortion."""
    w, h = (int(v) for v in image_size)
    K = np.asarray(K, dtype=float)
    return (
        f"image_width: {w}\n"
        f"image_height: {h}\n"
        f"camera_name: {name}\n"
        + _ros_matrix("camera_matrix", K)
        + "distortion_model: plumb_bob\n"
        + _ros_matrix("distortion_coefficients", np.reshape(coefficients, (1, 5)))
        + _ros_matrix("rectification_matrix", np.eye(3))
        + _ros_matrix("projection_matrix", np.c_[K, np.zeros(3)])
    )
