"""The lab's camera overlays with a fitted lens model: the model's predicted markers, trial-motion
circles and epipolar curves are drawn where the distorted cameras measure the markers, not
where pinhole cameras would see them."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from app.lab import Lab
from app.lab_state import Frame, LabSettings, Phase
from app.overlays import OverlayBuilder, ViewOptions
from app.render import compose, fundamental_from_cameras
from projkin.estimation.calibration import calibrate
from projkin.geometry.camera import lenses_of
from projkin.geometry.kinematics import predict
from projkin.estimation.uncertainty import prediction_covariance
from projkin.sim.trials import make_trials, random_configurations
from projkin.control.targets import epipolar_lines_in_right


def distance_to_polyline(p: np.ndarray, poly: np.ndarray) -> float:
    """Pixels from the point p (2,) to the nearest segment of poly (K, 2)."""
    a, b = poly[:-1], poly[1:]
    d = b - a
    t = np.clip(np.einsum("ki,ki->k", p - a, d) / np.maximum(np.einsum("ki,ki->k", d, d), 1e-300), 0, 1)
    return float(np.min(np.linalg.norm(a + t[:, None] * d - p, axis=1)))


@pytest.fixture(scope="module")
def lens_lab():
    """A lab whose cameras have barrel lenses (OpenCV k1 = −0.2 / −0.16), with the model fitted on
    the simulator's trial motions of that rig and a frame seen off the reference."""
    lab = Lab(LabSettings(seed=0), animate=0)
    scene = lab.scene
    scene.rig.k1 = (-0.2, -0.16)
    trials = make_trials(scene, sigma=0.1, rng=np.random.default_rng(1))
    model = calibrate(trials, distortion="division")
    assert model.distortion is not None
    st = lab.state
    st.model, st.phase = model, Phase.FITTED
    st.F = fundamental_from_cameras(model.P_left, model.P_right)
    # Of some configurations within the model's range, the one whose markers are farthest out.
    qs = random_configurations(scene, 40, 0.5, rng=np.random.default_rng(2))
    W, H = lab.image_size
    centre = np.array([(W - 1) / 2, (H - 1) / 2])
    q = qs[np.argmax([np.linalg.norm(scene.rig.project(scene.markers_world(q)) - centre, axis=-1).min()
                      for q in qs])]
    X = scene.markers_world(q)
    det = scene.rig.project(X)  # what the distorted cameras measure (noise-free)
    assert np.isfinite(det).all()
    st.q = q
    st.frame = Frame(q=q, images=np.zeros((2, H, W), np.uint8), detections=det, predictions=lab.predict(q),
                     markers_world=X)
    yield lab
    lab.close()


def test_overlays_of_a_lens_model_land_on_the_measured_markers(lens_lab: Lab):
    lab, st = lens_lab, lens_lab.state
    det = st.frame.detections
    joint = 1
    overlays = OverlayBuilder(lab).overlays(ViewOptions(circles_joint=joint, epipolar_marker=0, ellipses=False))
    pinhole = np.stack(predict(st.model, st.q))  # (2, M, 2): what pinhole cameras would show
    assert np.nanmax(np.linalg.norm(pinhole - det, axis=-1)) > 3.0  # the lens matters here
    for c, ov in enumerate(overlays):
        # Predicted markers: on the detections (model error, sub-pixel), not at the pinhole points.
        assert np.max(np.linalg.norm(ov.predictions - det[c], axis=-1)) < 0.5
        # Each marker's circle of the joint passes through its detection.
        assert len(ov.circles) == det.shape[1]
        for m, circle in enumerate(ov.circles):
            assert distance_to_polyline(det[c, m], circle) < 0.5
        # The epipolar curve of marker 0 (from the other image) passes through its detection
        # here; a straight pinhole line through the lens would not.
        assert ov.epipolar is None and ov.epipolar_curve is not None and len(ov.epipolar_curve) > 10
        assert distance_to_polyline(det[c, 0], ov.epipolar_curve) < 0.5
        image = compose(st.frame.images[c], ov, scale=0.5)
        assert image.shape == (st.frame.images.shape[1] // 2, st.frame.images.shape[2] // 2, 3)
        assert image.any()  # the curves and markers were drawn
    # Uncertainty ellipses: around the distorted predictions, with the measured images'
    # covariance (the lens's parameters and derivative included, projkin.estimation.uncertainty).
    model = st.model
    builder = OverlayBuilder(lab)
    polys, k = builder.ellipses(3.0)
    C = prediction_covariance(model.uncertainty, st.q[None])[0]
    u = model.uncertainty
    n = u.n_params - u.n_lens  # an uncertainty block without the lens (older model files) ...
    old_u = replace(u, lens=None, lens_centre=None, free_lens_centre=False, covariance=u.covariance[:n, :n],
                    prior_information=u.prior_information[:n, :n])
    old_polys = OverlayBuilder(lab)
    base = OverlayBuilder(lab)
    try:
        lab.state.model = replace(model, uncertainty=old_u)
        old_polys, old_k = old_polys.ellipses(3.0)
        lab.state.model = replace(model, distortion=None, uncertainty=old_u)  # ... and pinhole cameras
        pin_polys, pin_k = base.ellipses(3.0)
    finally:
        lab.state.model = model
    for c in range(2):
        assert len(polys[c]) == det.shape[1]
        for m, poly in enumerate(polys[c]):
            assert np.linalg.norm(poly[:-1].mean(axis=0) - st.frame.predictions[c, m]) < 1e-6
            # The ellipse's extent is √C's largest axis extent: its bounding box in each direction.
            assert np.isclose(np.ptp(poly, axis=0).max() / k, 2 * 3.0 * np.sqrt(np.diag(C[c, m])).max(), rtol=0.02)
            # Without the lens block the overlay carries the pinhole covariance through the lens
            # itself (J C Jᵀ: barrel lenses shrink it off-centre).
            old_size = np.ptp(old_polys[c][m], axis=0).max() / old_k
            pin_size = np.ptp(pin_polys[c][m], axis=0).max() / pin_k
            assert 0.9 < old_size / pin_size < 0.995  # barrel: 2-4 % smaller here, never the same


def test_hand_pick_guides_of_a_lens_model_pass_through_the_right_markers(lens_lab: Lab):
    # Picking a target by hand: the right image's guide of each left pick is the epipolar curve
    # as the right camera sees it, through that marker's right image.
    from types import SimpleNamespace

    from app.targets_gui import TargetsGui

    lab, st = lens_lab, lens_lab.state
    det = st.frame.detections
    tools = lab.target_tools
    tools.picks[:] = np.nan
    tools.picks[0] = det[0]
    tools.pick_camera, tools.pick_next, tools.moved_px = 1, 0, None
    W, H = lab.image_size
    owner = SimpleNamespace(options=ViewOptions(zoom=False), overlays=OverlayBuilder(lab))
    gui = SimpleNamespace(owner=owner, lab=lab, rois_shown=None)
    blank = [np.zeros((H, W, 3), np.uint8)] * 2  # full-resolution display: 1 px = 1 px
    try:
        out = TargetsGui.decorate(gui, blank)
    finally:
        tools.pick_camera = None
    guide = out[1].any(axis=-1)  # only the guides (and their labels) are drawn in the right image
    assert guide.any() and (out[1][guide][:, 2] == 0).all()  # the guide colour has no blue
    ys, xs = np.nonzero(guide)
    lines = epipolar_lines_in_right(st.model, det[0])
    right_lens = lenses_of(st.model).right
    for m in range(det.shape[1]):
        # Some guide pixel within 1.5 px of every right marker, and of every point of its
        # epipolar curve from border to border (a straight line is off by more at the ends).
        assert np.min(np.hypot(xs - det[1, m, 0], ys - det[1, m, 1])) < 1.5
        curve = right_lens.distort_line(lines[m], lab.image_size)
        straight = curve[0] + np.outer(np.linspace(0, 1, 50), curve[-1] - curve[0])
        assert np.max([distance_to_polyline(p, curve) for p in straight]) > 3.0  # the bend matters
        gaps = np.hypot(xs[None] - curve[:, :1], ys[None] - curve[:, 1:]).min(axis=1)
        assert gaps.max() < 1.5, gaps.max()
