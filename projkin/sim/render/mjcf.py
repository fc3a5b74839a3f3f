"""The realistic renderer's MuJoCo scene, as MJCF: the arm's geometries and the marker plate.

The arm's meshes are converted once to ``.obj`` with trimesh (MuJoCo cannot read COLLADA),
decimated for the CPU rasteriser and cached in ``CACHE_DIR``; its primitives become MJCF geoms of
the same size. The plate is a box with white discs on black, or ArUco tags (black modules on
white) standing ``MARKER_LIFT_M`` proud of it. `projkin.sim.render.realistic` builds its scene from
these.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import TYPE_CHECKING, cast

import cv2
import numpy as np

if TYPE_CHECKING:
    from projkin.sim.render.realistic import Look, PlateLook

CACHE_DIR = Path(os.environ.get("PROJKIN_CACHE", Path.home() / ".cache" / "projkin")) / "meshes"

#: Half-thickness of the discs and tag modules standing proud of the plate (no z-fighting with it).
MARKER_LIFT_M = 0.00003  # 30 µm: thicker discs show a lit wall that shifts their centroid by ~0.08 px


#: Triangles kept per arm mesh for rendering. A CPU rasteriser pays for every triangle in every
#: pass (the UR5's 96k triangles cost ~6 ms before a pixel is drawn); a few thousand per link
#: keep the silhouette within a few millimetres, less than a pixel at the rig's distance.
MAX_MESH_FACES = 4000


def decimated(mesh, max_faces: int):
    """``mesh`` with at most ``max_faces`` triangles (quadric decimation), or unchanged when it is
    small enough or the decimation library is not installed."""
    if max_faces <= 0 or len(mesh.faces) <= max_faces:
        return mesh
    try:
        return mesh.simplify_quadric_decimation(face_count=max_faces)
    except (ImportError, ModuleNotFoundError, ValueError):  # fast-simplification missing: full mesh
        return mesh


def mesh_obj(path: str, max_faces: int = MAX_MESH_FACES) -> str:
    """An ``.obj`` MuJoCo can read for mesh ``path``, decimated to ``max_faces`` triangles
    (converted once and cached)."""
    import trimesh

    key = hashlib.sha1(f"{os.path.abspath(path)}:{os.path.getmtime(path)}:{max_faces}".encode()).hexdigest()[:12]
    out = CACHE_DIR / f"{Path(path).stem}-{key}.obj"
    if not out.is_file():
        mesh = cast("trimesh.Trimesh", trimesh.load(path, force="mesh"))  # force="mesh": one Trimesh
        if path.lower().endswith((".stl", ".obj")) and len(mesh.faces) <= max_faces:
            return path
        CACHE_DIR.mkdir(parents=True, exist_ok=True)
        mesh = decimated(mesh, max_faces)
        tmp = out.with_suffix(f".{os.getpid()}.tmp.obj")
        mesh.export(tmp, include_texture=False)
        os.replace(tmp, out)
    return str(out)


def fmt(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.ravel(v))


def geom_xml(g, index: int, assets: list[str]) -> str | None:
    """MJCF geom for one Pinocchio geometry object (its placement is its mocap body's)."""
    kind = type(g.geometry).__name__
    rgba = np.asarray(g.meshColor, float)
    if not np.all(rgba >= 0) or rgba[3] <= 0:
        rgba = np.array([0.7, 0.7, 0.72, 1.0])
    common = f'rgba="{fmt(rgba)}" material="arm"'
    if g.meshPath and kind.startswith("BVH"):
        name = f"mesh{index}"
        assets.append(f'<mesh name="{name}" file="{mesh_obj(g.meshPath)}" scale="{fmt(g.meshScale)}"/>')
        return f'<geom type="mesh" mesh="{name}" {common}/>'
    if kind == "Cylinder":
        return f'<geom type="cylinder" size="{g.geometry.radius:.9g} {g.geometry.halfLength:.9g}" {common}/>'
    if kind == "Capsule":
        return f'<geom type="capsule" size="{g.geometry.radius:.9g} {g.geometry.halfLength:.9g}" {common}/>'
    if kind == "Sphere":
        return f'<geom type="sphere" size="{g.geometry.radius:.9g}" {common}/>'
    if kind == "Box":
        return f'<geom type="box" size="{fmt(np.asarray(g.geometry.halfSide))}" {common}/>'
    return None


def plate_extent(points_plate: np.ndarray, look: PlateLook) -> tuple[np.ndarray, np.ndarray]:
    """(lo (2,), hi (2,)): the plate's rectangle in its own frame (x, y), metres."""
    xy = points_plate[:, :2]
    if look.kind == "discs":
        reach = look.disc_radius_m
    else:
        reach = 0.5 * look.tag_size_m * (1 + 2 / 6)  # a white quiet zone of one module
    return xy.min(axis=0) - reach - look.margin_m, xy.max(axis=0) + reach + look.margin_m


def plate_xml(points_plate: np.ndarray, look: PlateLook, colors: Look) -> str:
    """Geoms of the plate in its own frame (z = normal, markers on the +z face at z = 0); marker i's
    geoms are named ``marker{i}`` (a disc) or ``marker{i}_{row}_{col}`` (a tag's black modules)."""
    lo, hi = plate_extent(points_plate, look)
    c, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    t = 0.004  # plate thickness
    base = colors.plate_black if look.kind == "discs" else colors.tag_white
    out = [
        f'<geom type="box" pos="{c[0]:.9g} {c[1]:.9g} {-t / 2:.9g}" size="{half[0]:.9g} {half[1]:.9g} {t / 2:.9g}" '
        f'rgba="{fmt(base)}" material="matte"/>'
    ]
    lift = MARKER_LIFT_M
    if look.kind == "discs":
        for i, p in enumerate(points_plate):
            out.append(
                f'<geom name="marker{i}" type="cylinder" pos="{p[0]:.9g} {p[1]:.9g} {p[2] + lift:.9g}" '
                f'size="{look.disc_radius_m:.9g} {lift:.9g}" rgba="{fmt(colors.disc_white)}" material="matte"/>'
            )
        return "\n".join(out)
    from projkin.vision.tags import aruco_dictionary

    dictionary = aruco_dictionary(look.aruco_dictionary)
    n = dictionary.markerSize + 2
    cell = look.tag_size_m / n
    if len(look.aruco_ids) < len(points_plate):
        raise ValueError(f"PlateLook.aruco_ids: {len(look.aruco_ids)} ids for {len(points_plate)} markers")
    for i, (p, tag) in enumerate(zip(points_plate, look.aruco_ids, strict=False)):  # ids may outnumber markers
        bits = cv2.aruco.generateImageMarker(dictionary, int(tag), n) < 128  # (n, n) True = black
        for r in range(n):
            for k in range(n):
                if bits[r, k]:
                    # image row r runs down = plate -y, column k runs right = plate +x
                    x = p[0] + (k + 0.5 - n / 2) * cell
                    y = p[1] - (r + 0.5 - n / 2) * cell
                    out.append(
                        f'<geom name="marker{i}_{r}_{k}" type="box" pos="{x:.9g} {y:.9g} {p[2] + lift:.9g}" '
                        f'size="{cell / 2:.9g} {cell / 2:.9g} {lift:.9g}" rgba="{fmt(colors.tag_black)}" '
                        'material="matte"/>'
                    )
    return "\n".join(out)
