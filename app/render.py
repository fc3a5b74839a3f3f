"""Virtual stereo images drawn with OpenCV, and the teaching overlays drawn on top of them.

Two stages, kept apart on purpose:

1. :func:`render_view` (from :mod:`projkin.sim.render.flat`, re-exported) makes the flat
   *measurement* image a detector sees; :mod:`projkin.sim.render` also has the realistic one.
2. :func:`compose` makes the *display* image: the measurement image in colour, at display scale,
   with detections, model predictions, targets, trails, trial circles and an epipolar line.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

# The measurement renderer lives in the simulator; re-exported here for the lab's callers.
from projkin.sim.render.flat import CameraView, RenderConfig, render_view
from projkin.sim.render.flat import sensor_noise as _sensor_noise


def lens_warp(view: CameraView, points_world: np.ndarray, k1: float, k2: float) -> np.ndarray:
    """World points (..., 3) moved, each at its own depth, to where the pinhole ``view`` sees them
    through the lens ``(k1, k2)`` (OpenCV radial distortion on normalised coordinates, as
    `projkin.sim.real_camera.project`): the flat renderer then draws a distorted image.
    Points behind the camera stay where they are."""
    P = np.asarray(points_world, float)
    T = np.asarray(view.T_world_camera, float)
    Xc = (P - T[:3, 3]) @ T[:3, :3]  # camera frame
    z = Xc[..., 2:3]
    front = z > 1e-6
    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.where(front, Xc[..., :2] / z, 0.0)
    r2 = np.sum(x * x, axis=-1, keepdims=True)
    xd = x * (1.0 + k1 * r2 + k2 * r2 * r2)
    warped = np.concatenate([xd * z, z], axis=-1)
    out = warped @ T[:3, :3].T + T[:3, 3]
    return np.where(front, out, P)


def render_exposure_view(
    view: CameraView,
    markers_world: np.ndarray,
    arm_points_world: np.ndarray | None,
    *,
    config: RenderConfig,
    jitter_px: float = 0.0,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """A motion-blurred flat measurement image: the noise-free renders at each sub-frame of the
    exposure averaged, then the sensor noise added once (as
    `projkin.sim.render.FlatRenderer.render_exposure`).

    Args:
        view: the camera.
        markers_world: (S, M, 3) marker centres at each of S sub-frames.
        arm_points_world: (S, L, 3) the arm's polyline at each sub-frame, or None.
        config: look of the image (its ``sensor_noise`` is added once, to the average).
        jitter_px: σ of the marker measurement noise: one displacement per marker for the
            whole exposure (the same marker drawn with the same error in every sub-frame).
        rng: noise generator.

    Returns:
        (H, W) uint8 image.
    """
    from dataclasses import replace

    rng = rng or np.random.default_rng()
    Xs = np.asarray(markers_world, float)
    if Xs.ndim != 3 or not len(Xs):
        raise ValueError(f"markers_world: expected (S, M, 3) sub-frames, S >= 1, got shape {Xs.shape}")
    clean = replace(config, sensor_noise=0.0)
    seed = int(rng.integers(2**63))  # the jitter's draw, repeated in every sub-frame
    acc = np.zeros(tuple(view.image_size)[::-1], np.float32)
    for k, X in enumerate(Xs):
        arm = None if arm_points_world is None else arm_points_world[k]
        acc += render_view(
            view, X, arm_points_world=arm, config=clean, jitter_px=jitter_px, rng=np.random.default_rng(seed)
        )
    acc /= np.float32(len(Xs))
    if config.sensor_noise > 0:
        H, W = acc.shape
        acc += _sensor_noise((H, W), rng) * np.float32(config.sensor_noise)
    return np.clip(acc, 0, 255).astype(np.uint8)


# --- Display -----------------------------------------------------------------------------------

# RGB colours, chosen to read on a projector as well as on a screen.
COLOR_DETECTION = (80, 255, 80)
COLOR_PREDICTION = (60, 200, 255)
COLOR_TARGET = (255, 70, 200)
COLOR_TRAIL = (255, 210, 60)
TRAIL_OPACITY = 0.5  # the trails are blended in: the markers drawn over them stay clear
COLOR_CIRCLE = (150, 150, 255)
COLOR_EPIPOLAR = (255, 140, 0)


@dataclass
class Overlay:
    """What to draw on one camera's display image (all in full-resolution pixels).

    Attributes:
        detections: (M, 2) detected centroids, NaN where lost.
        predictions: (M, 2) the model's predictions, or None.
        targets: (M, 2) servo targets, or None.
        trails: list of (K, M, 2) detections along each trial motion (the arcs of the paper's
            Fig 2), drawn as one polyline per marker and motion.
        circles: list of (K, 2) polylines: predicted trial-motion circles, or empty.
        epipolar: (3,) line (a, b, c) with a·u + b·v + c = 0, or None.
        epipolar_curve: (K, 2) polyline drawn instead of ``epipolar``: the epipolar line as a
            camera with lens distortion sees it (a curve), or None.
        selected: index of the marker whose epipolar line is drawn in the other image.
        caption: text drawn in the top-left corner.
    """

    detections: np.ndarray | None = None
    predictions: np.ndarray | None = None
    targets: np.ndarray | None = None
    trails: list[np.ndarray] = field(default_factory=list)
    circles: list[np.ndarray] = field(default_factory=list)
    epipolar: np.ndarray | None = None
    epipolar_curve: np.ndarray | None = None
    selected: int | None = None
    caption: str = ""


def _pt(p: np.ndarray, s: float) -> tuple[int, int]:
    # cv2 draws with 4 fractional bits (shift=4): sub-pixel placement at display scale.
    return int(round(p[0] * s * 16)), int(round(p[1] * s * 16))


def _pts(points: np.ndarray, s: float) -> np.ndarray:
    """(K, 2) int32 :func:`_pt` of every point at once (polylines: one call, not K)."""
    return np.round(np.asarray(points, float) * (s * 16)).astype(np.int32)


def roi_around(
    points: np.ndarray, image_size: tuple[int, int], *, pad: float = 60.0, min_width: float = 256.0
) -> tuple[float, float, float]:
    """A zoom window ``(u0, v0, width)`` with the image's aspect ratio around ``points (..., 2)``.

    Markers fill a small part of a 1024-pixel image seen from 2 m; a projector shows the
    interesting part better zoomed. The window is kept inside the image.
    """
    W, H = image_size
    p = np.asarray(points, float).reshape(-1, 2)
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) == 0:
        return 0.0, 0.0, float(W)
    lo, hi = p.min(axis=0) - pad, p.max(axis=0) + pad
    width = max(hi[0] - lo[0], (hi[1] - lo[1]) * W / H, min_width)
    width = min(width, float(W))
    height = width * H / W
    c = 0.5 * (lo + hi)
    u0 = float(np.clip(c[0] - width / 2, 0, W - width))
    v0 = float(np.clip(c[1] - height / 2, 0, H - height))
    return u0, v0, float(width)


def compose(
    image: np.ndarray, overlay: Overlay, scale: float = 0.5, roi: tuple[float, float, float] | None = None
) -> np.ndarray:
    """Display image: the measurement image in colour, with overlays.

    Args:
        image: (H, W) uint8 measurement image.
        overlay: what to draw (full-resolution pixel coordinates).
        scale: display width relative to the measurement image's width.
        roi: ``(u0, v0, width)`` zoom window (see :func:`roi_around`), or None for all of it.

    Returns:
        (round(H·scale), round(W·scale), 3) uint8 RGB.
    """
    H, W = image.shape
    w, h = max(int(round(W * scale)), 1), max(int(round(H * scale)), 1)
    if roi is not None:
        u0, v0, rw = roi
        s = w / rw
        # Affine crop-and-scale in one resampling step (sub-pixel window origin).
        A = np.array([[s, 0.0, -u0 * s], [0.0, s, -v0 * s]])
        small = cv2.warpAffine(image, A, (w, h), flags=cv2.INTER_LINEAR if s > 1 else cv2.INTER_AREA)
        off = np.array([u0, v0])
    else:
        small = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
        s = w / W
        off = np.zeros(2)
    out = cv2.cvtColor(small, cv2.COLOR_GRAY2RGB)
    aa = cv2.LINE_AA

    def shift(p):
        return None if p is None else np.asarray(p, float) - off

    overlay = Overlay(
        detections=shift(overlay.detections),
        predictions=shift(overlay.predictions),
        targets=shift(overlay.targets),
        trails=[shift(t) for t in overlay.trails],
        circles=[np.asarray(c, float) - off for c in overlay.circles],
        epipolar=None
        if overlay.epipolar is None
        else np.array(
            [
                overlay.epipolar[0],
                overlay.epipolar[1],
                overlay.epipolar[2] + overlay.epipolar[0] * off[0] + overlay.epipolar[1] * off[1],
            ]
        ),
        epipolar_curve=shift(overlay.epipolar_curve),
        selected=overlay.selected,
        caption=overlay.caption,
    )
    W, H = w / s, h / s

    if overlay.epipolar is not None and np.isfinite(overlay.epipolar).all():
        a, b, c = overlay.epipolar
        pts = []
        # Intersect the line with the image borders (full-res coordinates).
        for u in (0.0, W - 1.0):
            if abs(b) > 1e-12:
                pts.append((u, -(a * u + c) / b))
        for v in (0.0, H - 1.0):
            if abs(a) > 1e-12:
                pts.append((-(b * v + c) / a, v))
        pts = [p for p in pts if -1 <= p[0] <= W and -1 <= p[1] <= H]
        if len(pts) >= 2:
            cv2.line(out, _pt(np.array(pts[0]), s), _pt(np.array(pts[1]), s), COLOR_EPIPOLAR, 1, aa, 4)

    if overlay.epipolar_curve is not None and len(overlay.epipolar_curve) >= 2:
        cv2.polylines(out, [_pts(overlay.epipolar_curve, s)], False, COLOR_EPIPOLAR, 1, aa, 4)

    for poly in overlay.circles:
        poly = np.asarray(poly)
        ok = np.isfinite(poly).all(axis=1)
        if ok.sum() >= 2:
            cv2.polylines(out, [_pts(poly[ok], s)], False, COLOR_CIRCLE, 1, aa, 4)

    if overlay.trails:
        # Half-transparent, under the markers: every marker sits on its own trail, which must
        # not hide it.
        layer = out.copy()
        for trail in overlay.trails:
            trail = np.asarray(trail)  # (K, M, 2): one trial motion
            for m in range(trail.shape[1]):
                ok = np.isfinite(trail[:, m]).all(axis=1)
                if ok.sum() >= 2:
                    cv2.polylines(layer, [_pts(trail[ok, m], s)], False, COLOR_TRAIL, 1, aa, 4)
        cv2.addWeighted(layer, TRAIL_OPACITY, out, 1.0 - TRAIL_OPACITY, 0.0, dst=out)

    r = int(np.clip(round(6 * s), 5, 12))
    if overlay.targets is not None:
        for p in overlay.targets:
            if np.isfinite(p).all():
                x, y = _pt(p, s)
                cv2.rectangle(out, (x - r * 16, y - r * 16), (x + r * 16, y + r * 16), COLOR_TARGET, 1, aa, 4)
    if overlay.predictions is not None:
        for p in overlay.predictions:
            if np.isfinite(p).all():
                cv2.circle(out, _pt(p, s), (r + 3) * 16, COLOR_PREDICTION, 1, aa, 4)
    if overlay.detections is not None:
        for m, p in enumerate(overlay.detections):
            if np.isfinite(p).all():
                x, y = _pt(p, s)
                k = r * 16
                cv2.line(out, (x - k, y), (x + k, y), COLOR_DETECTION, 1, aa, 4)
                cv2.line(out, (x, y - k), (x, y + k), COLOR_DETECTION, 1, aa, 4)
                label = f"{m}" if overlay.selected != m else f"[{m}]"
                cv2.putText(
                    out, label, (x // 16 + r + 2, y // 16 - r), cv2.FONT_HERSHEY_SIMPLEX, 0.4, COLOR_DETECTION, 1, aa
                )
    for i, line in enumerate((overlay.caption or "").splitlines()):  # "\n": one more line
        cv2.putText(out, line, (6, 16 + 16 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (230, 230, 230), 1, aa)
    return out


def fundamental_from_cameras(P_left: np.ndarray, P_right: np.ndarray) -> np.ndarray:
    """F (3, 3) with x_rightᵀ F x_left = 0, from two cameras: F = [e']× P' P⁺ (HZ 9.1)."""
    C = np.linalg.svd(P_left)[2][-1]  # left camera centre, P C = 0
    e = P_right @ C
    ex = np.array([[0, -e[2], e[1]], [e[2], 0, -e[0]], [-e[1], e[0], 0]])
    F = ex @ P_right @ np.linalg.pinv(P_left)
    return F / np.linalg.norm(F)


def epipolar_lines(F: np.ndarray, x_left: np.ndarray | None, x_right: np.ndarray | None):
    """Epipolar lines of one left point in the right image (F x) and of one right point in the
    left image (Fᵀ x'); either is None when its point is missing."""

    def line(M, x):
        if x is None or not np.isfinite(x).all():
            return None
        ell = M @ np.array([x[0], x[1], 1.0])
        return ell / max(np.hypot(ell[0], ell[1]), 1e-300)

    return line(F, x_left), line(F.T, x_right)


def period_ticks(n: int, max_ticks: int = 7) -> list[int]:
    """Servo periods 1…n to label on an axis: 1 and the multiples of the smallest of 1, 2, 5,
    10, 20, … that gives at most ``max_ticks`` labels."""
    if n < 1:
        return []
    step = 1
    while n // step + 1 > max_ticks:
        step = step * 5 // 2 if str(step).startswith("2") else step * 2
    return sorted({1} | set(range(step, n + 1, step)))


def _decade(dec: int) -> str:
    """10**dec as a plain number: 0.01, 0.1, 1, 10, 100 (1e-4 beyond)."""
    return f"{10.0**dec:g}"


def plot_convergence(errors: np.ndarray, size: tuple[int, int] = (640, 400), title: str = "") -> np.ndarray:
    """Log-scale image error per servo period, drawn with OpenCV (no plotting dependency).

    Args:
        errors: (K,) image error in pixels per servo period (period 1 first).
        size: (width, height) of the plot.
        title: caption.

    Returns:
        (H, W, 3) uint8 RGB.
    """
    W, H = size
    img = np.full((H, W, 3), 255, np.uint8)
    left, right, top, bottom = 78, 16, 28, 44  # the y label stands left of the tick labels
    pw, ph = W - left - right, H - top - bottom
    e = np.asarray(errors, float)
    e = e[np.isfinite(e) & (e > 0)]
    cv2.rectangle(img, (left, top), (left + pw, top + ph), (0, 0, 0), 1)
    if title:
        cv2.putText(img, title, (left, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    label = "servo period (dt = 0.1 s)"
    (tw, _), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
    cv2.putText(img, label, (left + (pw - tw) // 2, H - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    # The y label, turned upright, in the margin left of the tick labels: never over the curve.
    ylabel = "image error (px, log scale)"
    (tw, th), _ = cv2.getTextSize(ylabel, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
    strip = np.full((th + 8, tw + 4, 3), 255, np.uint8)
    cv2.putText(strip, ylabel, (2, th + 2), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    strip = np.rot90(strip).copy()  # reads bottom to top
    y0 = top + max((ph - strip.shape[0]) // 2, 0)
    hgt = min(strip.shape[0], H - y0)
    img[y0 : y0 + hgt, 4 : 4 + strip.shape[1]] = strip[:hgt]
    if len(e) == 0:
        return img
    lo = np.floor(np.log10(e.min()))
    hi = np.ceil(np.log10(e.max()))
    if hi <= lo:
        hi = lo + 1
    n = len(e)

    def xy(period, val):
        x = left + ((period - 1) / max(n - 1, 1)) * pw
        y = top + (hi - np.log10(val)) / (hi - lo) * ph
        return int(round(x)), int(round(y))

    for dec in range(int(lo), int(hi) + 1):
        _, y = xy(1, 10.0**dec)
        cv2.line(img, (left, y), (left + pw, y), (220, 220, 220), 1)
        text = _decade(dec)
        (tw, _), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)
        cv2.putText(img, text, (left - 6 - tw, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    for period in period_ticks(n):
        x, _ = xy(period, 10.0**lo)
        cv2.line(img, (x, top + ph), (x, top + ph + 4), (0, 0, 0), 1)
        text = str(period)
        (tw, _), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)
        cv2.putText(img, text, (x - tw // 2, top + ph + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    pts = np.array([xy(k + 1, v) for k, v in enumerate(e)], np.int32)
    cv2.polylines(img, [pts], False, (200, 40, 40), 2, cv2.LINE_AA)
    cv2.rectangle(img, (left, top), (left + pw, top + ph), (0, 0, 0), 1)  # over the grid lines
    return img
