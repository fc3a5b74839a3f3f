"""Record simulated trial motions as image files: a `projkin-images/1` folder, as a real rig would.

The renderer (realistic when a GL context can be made, else flat) draws both cameras' images at
each configuration; the index names them with the joint readings, so ``projkin
trials-from-images`` can turn the folder back into trial data. The true marker images are
returned beside, for measuring the detection.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

ARUCO_TAGS = ("DICT_4X4_50", (3, 7, 21, 42))


def record_images(
    folder: str | Path,
    scene,
    qs,
    joints,
    *,
    kind: str = "discs",
    effects=None,
    rng: np.random.Generator | None = None,
    notice=None,
    renderer: str = "realistic",
    jpeg_quality: int | None = None,
    sigma_px: float = 0.0,
) -> tuple[Path, np.ndarray]:
    """Render ``qs`` into ``folder`` (``img/left_000.png`` …) and write ``folder/index.json``.

    Args:
        folder: created if missing.
        scene: the simulator's SimScene.
        qs: (S, n) joint configurations, in recording order.
        joints: (S,) the moving joint of each sample (None / -1 for "taken elsewhere").
        kind: "discs" (white discs on a black plate: blobs found from their first-sample
            positions) or "aruco" (tags ``ARUCO_TAGS``; needs the realistic renderer).
        effects: `projkin.sim.render.CameraEffects` (blur, noise, exposure, distortion).
        rng: generator of the sensor noise.
        notice: callable given a message when the renderer falls back to flat images.
        renderer: "realistic" or "flat".
        jpeg_quality: write JPEG files of this quality instead of PNG.
        sigma_px: the markers' image noise, pixels per coordinate, as ``projkin trials-from-images``
            detects them: each marker's image displaced by the part of σ the detector's own noise
            on these images leaves (:mod:`projkin.sim.render.marker_noise`); a σ below that noise
            gives that noise.

    Returns:
        ``(index path, true images (S, 2, M, 2))``.

    Raises:
        ValueError: for an unknown kind, mismatched lengths, or ArUco tags without a GL context.
    """
    from projkin.sim.render import camera_views, make_renderer
    from projkin.sim.render.realistic import PlateLook

    if kind not in ("discs", "aruco"):
        raise ValueError(f"kind: expected 'discs' or 'aruco', got {kind!r}")
    qs = np.asarray(qs, dtype=float)
    joints = list(joints)
    if qs.ndim != 2 or len(joints) != len(qs) or not len(qs):
        raise ValueError(f"qs (S, n) and joints (S,) must have the same length ≥ 1, got {qs.shape} and {len(joints)}")
    kw = {} if effects is None else {"effects": effects}
    r = make_renderer(
        scene,
        renderer,
        plate=PlateLook(kind=kind),
        rng=rng or np.random.default_rng(0),
        notice=notice or (lambda m: None),
        **kw,
    )
    try:
        if kind == "aruco" and r.name == "flat":
            raise ValueError("ArUco plates need the realistic renderer (no GL context could be made)")
        folder = Path(folder)
        (folder / "img").mkdir(parents=True, exist_ok=True)
        views = camera_views(scene.rig)
        if sigma_px > 0:
            r.jitter_px = marker_noise(scene, r, views, kind, qs).jitter_px(sigma_px)
        ext = "png" if jpeg_quality is None else "jpg"
        params = [] if jpeg_quality is None else [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)]
        samples: list[dict[str, Any]] = []
        seen: list[np.ndarray] = []
        for k, (q, j) in enumerate(zip(qs, joints, strict=True)):
            entry: dict[str, Any] = {"q": [float(v) for v in q], "joint": None if j is None or j < 0 else int(j)}
            for c, cam in enumerate(("left", "right")):
                img, _ = r.render(q, views[c])
                name = f"img/{cam}_{k:03d}.{ext}"
                cv2.imwrite(str(folder / name), img, params)
                entry[cam] = name
            samples.append(entry)
            seen.append(scene.rig.project(scene.markers_world(q)))
    finally:
        r.close()
    truth = np.array(seen)
    markers = (
        {"aruco": ARUCO_TAGS[0], "ids": list(ARUCO_TAGS[1])}
        if kind == "aruco"
        else {"blobs": {"left": truth[0, 0].tolist(), "right": truth[0, 1].tolist()}}
    )
    index = {
        "format": "projkin-images/1",
        "n_markers": scene.n_markers,
        "markers": markers,
        "reference_q": [float(v) for v in scene.robot.q_reference],
        "samples": samples,
    }
    path = folder / "index.json"
    path.write_text(json.dumps(index, indent=1))
    return path, truth


def marker_noise(scene, renderer, views, kind: str, qs: np.ndarray):
    """The detector's own noise on ``renderer``'s images of ``kind`` markers, measured at the
    first, middle and last of ``qs (S, n)`` with the detector ``projkin trials-from-images`` runs
    (`projkin.vision.images.MarkerFinder`, started at the true images)."""
    from projkin.sim.render.marker_noise import calibrate_marker_noise
    from projkin.vision.images import MarkerFinder, MarkerSpec

    def detect(image: np.ndarray, c: int, true: np.ndarray) -> np.ndarray:
        camera = ("left", "right")[c]
        if kind == "aruco":
            spec = MarkerSpec("aruco", ARUCO_TAGS[0], list(ARUCO_TAGS[1]))
        else:
            spec = MarkerSpec("blobs", seeds={camera: true})
        return MarkerFinder(spec, scene.n_markers, camera).find(image, true)

    qs = np.asarray(qs, float)
    picks = qs[sorted({0, len(qs) // 2, len(qs) - 1})]
    return calibrate_marker_noise(renderer, views, picks, lambda q: scene.rig.project(scene.markers_world(q)), detect)
