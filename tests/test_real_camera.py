"""The real camera in the simulator: lens, latency, motion blur, against the simulator's truth."""

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from helpers.gl import GL_OK, gl
from projkin.baselines import run_loop
from projkin.sim.real_camera import CameraPlant, RealCamera, project
from projkin.sim.render import CameraEffects, FlatRenderer, camera_views, make_renderer
from projkin.sim.render.effects import vignetting_gain
from projkin.sim.render.realistic import PlateLook
from projkin.sim.rig import intrinsics
from projkin.sim.scene import make_scene

MARKERS = "aruco" if GL_OK else "discs"  # tags need the realistic renderer; without GL, flat discs


@pytest.fixture(scope="module")
def scene():
    """rx90 seen from 1 m by 512×384 cameras of focal 600 px: the markers' pixels of the default
    2 m / 1200 px rig at a quarter of its pixels."""
    s = make_scene("rx90", distance=1.0)
    K = intrinsics(600.0, 600.0, 255.5, 191.5)
    return replace(s, rig=replace(s.rig, K_left=K, K_right=K.copy(), image_size=(512, 384)))


def plant(scene, **camera):
    cam = replace(RealCamera(), **camera)
    return CameraPlant(scene, scene.robot.q_reference, camera=cam, markers=MARKERS, rng=np.random.default_rng(0),
                       notice=lambda m: None)


def dist(a, b):
    return np.hypot(*(np.asarray(a) - np.asarray(b)).reshape(-1, 2).T)


@pytest.mark.parametrize("kw, match", [
    ({"exposure": 1.5}, "exposure"), ({"exposure": -0.1}, "exposure"), ({"exposure": float("nan")}, "exposure"),
    ({"latency_periods": -1}, "latency_periods"), ({"latency_periods": 1.5}, "latency_periods"),
    ({"sub_frames": 0}, "sub_frames"), ({"noise": -1.0}, "noise"), ({"vignetting": 1.0}, "vignetting"),
    ({"k1": float("inf")}, "k1"), ({"principal_offset": (1.0,)}, "principal_offset"),
    ({"jpeg_quality": 0}, "jpeg_quality"), ({"trial_jpeg_quality": 101}, "trial_jpeg_quality"),
])
def test_camera_config_errors(kw, match):
    with pytest.raises(ValueError, match=match):
        RealCamera(**kw)


def test_defaults_sharp_twin_and_exposure_times():
    cam = RealCamera()
    assert (cam.exposure, cam.latency_periods, cam.k1, cam.k2, cam.principal_offset, cam.vignetting,
            cam.trial_jpeg_quality) == (0.3, 1, -0.15, 0.02, (12.0, -8.0), 0.25, 85)
    sharp = cam.sharp()
    assert (sharp.exposure, sharp.latency_periods) == (0.0, 0) and replace(sharp, exposure=0.3, latency_periods=1) == cam
    s = cam.exposure_offsets(0.1)
    assert len(s) == cam.sub_frames and s.max() < 0.1 and s.min() > 0.1 - 0.03
    assert s.mean() == pytest.approx(0.1 - 0.3 * 0.1 / 2)
    np.testing.assert_allclose(sharp.exposure_offsets(0.1), [0.1])
    with pytest.raises(ValueError, match="vignetting"):
        CameraEffects(vignetting=-0.1)
    g = vignetting_gain((384, 512), 0.25)
    assert g[0, 0] == pytest.approx(0.75) and g[-1, -1] == pytest.approx(0.75) and g.max() == pytest.approx(1.0, abs=1e-4)


@gl
def test_plant_errors_and_interface(scene):
    with pytest.raises(ValueError, match="markers"):
        CameraPlant(scene, scene.robot.q_reference, markers="dots")
    with pytest.raises(ValueError, match="dt"):
        CameraPlant(scene, scene.robot.q_reference, dt=0.0, markers=MARKERS)
    with pytest.raises(ValueError, match="camera"):
        CameraPlant(scene, scene.robot.q_reference, camera=CameraEffects(), markers=MARKERS)
    p = plant(scene, exposure=0.0, latency_periods=0)
    with pytest.raises(ValueError, match="qdot"):
        p.command(np.zeros(3))
    with pytest.raises(ValueError, match="predicted"):
        p.read(predicted=(np.zeros((2, 2)), np.zeros((2, 2))))
    # run_loop drives it like a ScenePlant
    tl, tr = p.true_images()
    hold = SimpleNamespace(target_left=tl, target_right=tr, step=lambda q, l, r: SimpleNamespace(qdot=np.zeros(q.size)))
    log = run_loop(hold, p, 2)
    assert log.error_px == pytest.approx(np.zeros(3), abs=1e-12) and p.reads == 2 and p.t == pytest.approx(0.2)
    p.close()


@gl
@pytest.mark.parametrize("latency", [0, 2])
def test_latency_shows_in_the_reading_exactly_that_many_periods_later(scene, latency):
    p = plant(scene, exposure=0.0, latency_periods=latency)
    q0 = p.read()[0]
    v = np.zeros(q0.size)
    v[0] = 0.5
    p.command(v)
    moved_at = None
    for k in range(1, latency + 3):
        q = p.read()[0]
        if moved_at is None and not np.allclose(q, q0):
            moved_at = k
            np.testing.assert_allclose(q - q0, 0.1 * v, atol=1e-12)  # one period at constant velocity
        p.command(np.zeros(q0.size))
    assert moved_at == latency + 1  # the next reading without latency, `latency` periods later with it
    p.close()


@gl
def test_speed_cap_and_joint_limits(scene):
    p = plant(scene, exposure=0.0, latency_periods=0)
    q0 = p.q.copy()
    v = np.zeros(q0.size)
    v[1] = 5.0
    p.command(v)
    assert p.q[1] - q0[1] == pytest.approx(0.1)  # clipped at 1 rad/s
    hi = scene.robot.q_upper
    near = q0.copy()
    near[1] = hi[1] - 0.02
    p.place(near)
    p.command(v)
    assert p.q[1] == pytest.approx(hi[1])
    np.testing.assert_allclose(p.q_at(0.05)[1], hi[1])  # stopped at the limit mid-period
    p.close()


@gl
def test_sharp_image_detections_match_the_true_projection_through_the_lens(scene):
    p = plant(scene, exposure=0.0, latency_periods=0)
    assert p.renderer_name == ("realistic" if GL_OK else "flat")
    q = p.q.copy()
    q[0] += 0.3  # the plate towards the image's edge, where the lens moves it by ~2 px
    for k, at in enumerate((p.q.copy(), q)):
        p.place(at)
        _, left, right = p.read()
        truth = np.stack(p.true_images())
        assert np.isfinite(truth).all() and np.isfinite(np.stack([left, right])).all() and p.lost == 0
        d = dist(np.stack([left, right]), truth)
        assert np.median(d) < 0.1 and d.max() < 0.3, d
        assert p.t_image == p.t
    if GL_OK:  # the lens and the principal point do move the markers: the pinhole is pixels off
        assert dist(project(p.view_scene, p.q), truth).max() > 1.5
        shifted = project(scene, p.q, *p.lens)
        np.testing.assert_allclose(np.median(truth - shifted, axis=(0, 1)), [12.0, -8.0], atol=2.0)
    p.close()


@gl
def test_blur_lags_to_mid_exposure_loses_tags_at_speed_and_is_sharp_at_rest(scene):
    p = plant(scene, latency_periods=0)
    n = p.q.size
    v = np.zeros(n)
    v[0] = 0.2  # ~5 px per period: blurred over ~1.5 px, still found
    p.read()
    p.command(v)
    _, left, right = p.read()
    found = np.stack([left, right])
    assert p.t_image == pytest.approx(p.t - 0.3 * p.dt / 2)
    np.testing.assert_allclose(p.q_image, p.q - 0.3 * p.dt / 2 * v, atol=1e-12)
    at_image, at_reading = np.stack(p.true_images_at(p.q_image)), np.stack(p.true_images())
    ok = np.isfinite(found).all(-1)
    assert ok.sum() >= 6
    lag = dist(at_image, at_reading)[ok.ravel()]
    assert lag.min() > 0.5  # the markers moved that much between mid-exposure and the reading
    d_image, d_reading = dist(found, at_image)[ok.ravel()], dist(found, at_reading)[ok.ravel()]
    assert np.median(d_image) < 0.2 and (d_image < 0.5 * d_reading).all(), (d_image, d_reading)

    v[0] = 1.0  # ~25 px per period, blurred over ~7.5 px: tags past decoding
    p.command(v)
    _, left, right = p.read()
    found = np.stack([left, right])
    ok = np.isfinite(found).all(-1)
    if MARKERS == "aruco":
        assert p.lost >= 6 and ok.sum() <= 2
    else:  # discs survive the blur; their centres lag to mid-exposure
        d_image = dist(found, np.stack(p.true_images_at(p.q_image)))[ok.ravel()]
        d_reading = dist(found, np.stack(p.true_images()))[ok.ravel()]
        assert (d_image < 0.3 * d_reading).all()

    p.command(np.zeros(n))  # a period at rest: sharp again
    _, left, right = p.read()
    found = np.stack([left, right])
    assert p.lost == 0 and np.median(dist(found, np.stack(p.true_images()))) < 0.1
    assert p.lost_total >= (6 if MARKERS == "aruco" else 0)
    p.close()


@gl
def test_render_exposure_of_one_configuration_is_the_render(scene):
    views = camera_views(scene.rig)
    q = scene.robot.q_reference
    flat = FlatRenderer(scene, rng=np.random.default_rng(0))
    flat.config.sensor_noise = 0.0
    np.testing.assert_array_equal(flat.render_exposure(q[None], views[0]), flat.render(q, views[0])[0])
    if GL_OK:
        r = make_renderer(scene, plate=PlateLook(kind="aruco"), effects=CameraEffects(blur_px=0.0, noise=0.0),
                          rng=np.random.default_rng(0))
        a, b = r.render_exposure(q[None], views[0]).astype(float), r.render(q, views[0], with_depth=False)[0]
        assert np.abs(a - b).mean() < 0.5
        # two configurations averaged: between the two renders
        q2 = q.copy()
        q2[0] += 0.02
        c = r.render(q2, views[0], with_depth=False)[0].astype(float)
        m = r.render_exposure(np.stack([q, q2]), views[0]).astype(float)
        assert np.abs(m - 0.5 * (b + c)).mean() < 0.5 < np.abs(b - c).mean()
        r.close()


@gl
@pytest.mark.skipif(not GL_OK, reason="ArUco tags need the realistic renderer (no GL context)")
def test_tags_blurred_past_decoding_are_found_by_the_tracker_at_mid_exposure(scene):
    cam = replace(RealCamera(), latency_periods=0)
    p = CameraPlant(scene, scene.robot.q_reference, camera=cam, markers="aruco", track_blur=True,
                    rng=np.random.default_rng(0), notice=lambda m: None)
    decoder = CameraPlant(scene, scene.robot.q_reference, camera=cam, markers="aruco",
                          rng=np.random.default_rng(0), notice=lambda m: None)
    n = p.q.size
    for x in (p, decoder):
        x.read()  # sharp at rest: the tracker's reference view
    v = np.zeros(n)
    v[0] = 1.0  # ~25 px per period, blurred over ~7.5 px: past decoding
    for x in (p, decoder):  # two periods at speed, read after each as a servo does
        x.command(v)
        x.read()
        x.command(v)
    _, l_dec, r_dec = decoder.read()
    assert np.isfinite(np.stack([l_dec, r_dec])).all(-1).sum() <= 2  # the decoder alone loses them
    _, left, right = p.read()
    found = np.stack([left, right])
    ok = np.isfinite(found).all(-1)
    assert ok.sum() >= 6
    d_image = dist(found, np.stack(p.true_images_at(p.q_image)))[ok.ravel()]
    d_reading = dist(found, np.stack(p.true_images()))[ok.ravel()]
    # Within a pixel of mid-exposure (0.3-0.7 px here), a tenth of how far the reading's projection is.
    assert np.median(d_image) < 0.8 and (d_image < 0.2 * d_reading).all(), (d_image, d_reading)
    p.close()
    decoder.close()
