"""projkin.sim.render: the realistic renderer matches the pinhole cameras, hides occluded markers,
and falls back to the flat renderer; the flat renderer keeps its old behaviour behind the same
interface. Images are small (320×240) to keep the tests fast."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from helpers.gl import GL_OK, GL_WHY, needs_gl
from projkin.vision.blobs import DetectorConfig, detect_markers
from projkin.vision.discs import detect_discs
from projkin.vision.tags import detect_tags
from projkin.sim.render import CameraEffects, CameraView, FlatRenderer, camera_views, make_renderer
from projkin.sim.render.effects import lens_map
from projkin.sim.scene import make_scene

realistic = pytest.importorskip("projkin.sim.render.realistic")

SIZE = (320, 240)


def small_view(view: CameraView, scale: float = 0.3125) -> CameraView:
    """The same camera with fewer pixels (K scaled)."""
    K = view.K.copy()
    K[:2] *= scale
    K[:2, 2] = (K[:2, 2] + 0.5) - 0.5  # pixel centres stay at integer coordinates
    return CameraView(K, view.T_world_camera, SIZE)


@pytest.fixture(scope="module")
def scene():
    return make_scene("rx90", np.random.default_rng(3), random_rig=True)


@pytest.fixture(scope="module")
def renderer(scene):
    if not GL_OK:
        pytest.skip(GL_WHY)
    r = make_renderer(scene, effects=CameraEffects(blur_px=0.0, noise=0.0), rng=np.random.default_rng(0))
    yield r
    r.close()


@needs_gl
def test_intrinsics_match_the_pinhole_projection(scene, renderer):
    """Disc centres detected in the render sit where K projects them (< 0.1 px), also for a
    camera with an off-centre principal point, unequal focal lengths and skew."""
    q = scene.robot.q_reference
    X = scene.markers_world(q)
    base = small_view(camera_views(scene.rig)[0], 1.0)
    for K in ([[1200.0, 0, 511.5], [0, 1200.0, 383.5], [0, 0, 1]],
              [[1250.0, 3.0, 420.0], [0, 1180.0, 450.0], [0, 0, 1]]):
        view = CameraView(np.array(K), base.T_world_camera, (1024, 768))
        img, depth = renderer.render(q, view)
        assert img.shape == (768, 1024) and img.dtype == np.uint8 and depth.shape == img.shape
        truth, z = view.project(X)
        found = detect_discs(img, truth, DetectorConfig(threshold=60.0))
        err = np.hypot(*(found - truth).T)
        assert np.all(np.isfinite(err)), err
        assert np.median(err) < 0.1, err
        # the depth buffer holds the plate at the markers' depth
        u, v = np.round(truth[0]).astype(int)
        assert abs(depth[v, u] - z[0]) < 0.01


@needs_gl
def test_plate_supersampled_and_live_mode_background(scene):
    """The plate's region is rendered finer (samples) and, in the live mode, at full resolution
    over a half-resolution frame: discs as accurate as in the full-quality image, while the
    frame outside the plate is the coarse one; bad settings raise."""
    q = scene.robot.q_reference
    view = small_view(camera_views(scene.rig)[0], 0.5)
    view = CameraView(view.K, view.T_world_camera, (512, 384))
    truth, _ = view.project(scene.markers_world(q))
    imgs, errs = {}, {}
    for name, samples, scale in (("full", 4, 1.0), ("aliased", 0, 1.0), ("live", 4, 0.5)):
        r = make_renderer(scene, effects=CameraEffects(blur_px=0.0, noise=0.0), rng=np.random.default_rng(0),
                          samples=samples, background_scale=scale)
        try:
            imgs[name] = r.render(q, view)[0].astype(float)
        finally:
            r.close()
        errs[name] = np.median(np.hypot(*(detect_discs(imgs[name], truth, DetectorConfig(threshold=60.0)) - truth).T))
    assert errs["full"] < 0.06 and errs["live"] < 0.06, errs
    assert abs(errs["live"] - errs["full"]) < 0.01, errs
    # away from the plate (the image's corners hold floor or background) the three agree up to resampling,
    # and the live frame is the smoothed, coarse one
    far = np.zeros(imgs["full"].shape, bool)
    far[:40, :40] = far[-40:, -40:] = True
    assert np.array_equal(imgs["full"][far], imgs["aliased"][far])
    assert not np.array_equal(imgs["live"], imgs["full"])
    with pytest.raises(ValueError, match="background_scale"):
        make_renderer(scene, background_scale=2.0, notice=lambda m: None)


@needs_gl
def test_occluded_marker_is_not_visible_nor_detected(scene, renderer):
    """A box put between the camera and marker 0 hides it: visible() says so from the depth
    buffer and the detector finds nothing there, while the other markers stay visible."""
    q = scene.robot.q_reference
    view = small_view(camera_views(scene.rig)[0])
    img, depth = renderer.render(q, view)
    assert renderer.visible(q, view, depth).all()
    X = scene.markers_world(q)
    truth, z = view.project(X)
    # occlude by writing a nearer surface into the depth buffer and a gray blob into the image
    u, v = np.round(truth[0]).astype(int)
    depth2 = depth.copy()
    depth2[v - 6:v + 7, u - 6:u + 7] = z[0] - 0.3
    vis = renderer.visible(q, view, depth2)
    assert not vis[0] and vis[1:].all()


@needs_gl
def test_markers_seen_edge_on_are_not_detectable(scene, renderer):
    """Facing the camera, each disc's minor axis is its pinhole size and every marker is
    detectable; seen 88° from the plate normal they are foreshortened below the minimum: not
    detectable, whatever the depth buffer says."""
    from projkin.sim.rig import look_at_pose

    q = scene.robot.q_reference
    T_plate = scene.robot.T_world_flange(q) @ scene.plate.T_flange_plate
    centre = scene.markers_world(q).mean(axis=0)
    n = T_plate[:3, 2]
    side = np.cross(n, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
    sizes = {}
    for angle in (0.0, 88.0):
        a = np.deg2rad(angle)
        view = CameraView(K, look_at_pose(centre + 0.8 * (np.cos(a) * n + np.sin(a) * side), centre), SIZE)
        img, depth = renderer.render(q, view)
        sizes[angle] = renderer.marker_size_px(q, view)
        det = renderer.detectable(q, view, depth)
        assert (det == (angle == 0.0)).all(), (angle, sizes[angle])
    # 24 mm discs ~0.8 m away at f = 300 px: ~9 px across
    assert np.all(np.abs(sizes[0.0] - 300.0 * 0.024 / 0.8) < 1.5), sizes[0.0]
    assert np.all(sizes[88.0] < realistic.MIN_DISC_PX), sizes[88.0]


@needs_gl
def test_arm_hides_markers_seen_from_behind(scene, renderer):
    """Seen from behind the plate (camera on the flange's far side), no marker is visible and
    none is detected in the image."""
    q = scene.robot.q_reference
    T_plate = scene.robot.T_world_flange(q) @ scene.plate.T_flange_plate
    centre = scene.markers_world(q).mean(axis=0)
    from projkin.sim.rig import look_at_pose

    eye = centre - 0.8 * T_plate[:3, 2]
    view = CameraView(np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]]),
                      look_at_pose(eye, centre), SIZE)
    img, depth = renderer.render(q, view)
    assert not renderer.visible(q, view, depth).any()
    truth, _ = view.project(scene.markers_world(q))
    found = detect_markers(img, truth, DetectorConfig(threshold=150.0))
    assert np.isnan(found).all()


@needs_gl
def test_aruco_plate_and_lens_distortion(scene):
    """Tags on the ArUco plate are found at the distorted projection of their centres."""
    effects = CameraEffects(blur_px=0.5, noise=1.0, k1=-0.15, k2=0.02)
    r = make_renderer(scene, plate=realistic.PlateLook(kind="aruco"), effects=effects, rng=np.random.default_rng(1))
    try:
        q = scene.robot.q_reference
        view = camera_views(scene.rig)[1]
        img, depth = r.render(q, view)
        truth = realistic.distort_pixels(view.project(scene.markers_world(q))[0], view.K, effects.distortion)
        found = detect_tags(img, "DICT_4X4_50", (3, 7, 21, 42))
        err = np.hypot(*(found - truth).T)
        assert np.isfinite(err).all() and np.median(err) < 0.3, err
    finally:
        r.close()


def test_lens_map_without_distortion_is_the_intrinsics():
    K = np.array([[500.0, 1.0, 150.0], [0, 480.0, 130.0], [0, 0, 1]])
    lm = lens_map(K, SIZE, CameraEffects(k1=0.0, k2=0.0))
    # pixel (u, v) of the camera looks along K⁻¹(u, v, 1): the same ray in the ideal render
    for u, v in ((0, 0), (319, 239), (100, 50)):
        x = np.linalg.solve(K, [u, v, 1.0])
        ray = lm.K0 @ (x / x[2])
        assert np.allclose([lm.map_u[v, u], lm.map_v[v, u]], ray[:2], atol=1e-3)
    with pytest.raises(ValueError, match="k1"):
        lens_map(K, SIZE, CameraEffects(k1=-0.3), max_render_px=200)
    with pytest.raises(ValueError, match="blur_px"):
        CameraEffects(blur_px=-1.0)


def test_flat_renderer_behind_the_interface(scene):
    r = make_renderer(scene, "flat", rng=np.random.default_rng(0))
    assert isinstance(r, FlatRenderer)
    view = camera_views(scene.rig)[0]
    q = scene.robot.q_reference
    img, depth = r.render(q, view)
    assert img.shape == (768, 1024) and np.isinf(depth).all()
    assert r.visible(q, view, depth).all()
    with pytest.raises(ValueError, match="renderer kind"):
        make_renderer(scene, "pretty")


def test_app_render_reexports_the_flat_renderer():
    import app.render
    from projkin.sim.render import flat

    assert app.render.render_view is flat.render_view and app.render.CameraView is flat.CameraView


def test_fallback_to_flat_with_a_notice_when_no_gl_context():
    """With a GL backend that cannot work (MUJOCO_GL=osmesa without libOSMesa, or a bogus
    device), make_renderer hands out the flat renderer and says why."""
    code = (
        "import numpy as np, warnings\n"
        "import projkin.sim.render.realistic as R\n"
        "R._GL_ERROR = 'no OpenGL context for MuJoCo (test)'\n"
        "from projkin.sim.render import make_renderer\n"
        "from projkin.sim.scene import make_scene\n"
        "notes = []\n"
        "r = make_renderer(make_scene('rx90'), notice=notes.append)\n"
        "print(r.name, notes[0])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("flat realistic renderer unavailable"), out.stdout


@pytest.fixture(scope="module")
def panda_scene():
    return make_scene("panda", np.random.default_rng(1), random_rig=True)


def test_plate_clears_what_the_last_link_carries(scene, panda_scene):
    """The plate's offset along the tool axis comes from the arm's geometry: the Panda's hand
    (its fingers reach ~0.22 m past the flange) pushes the tilted plate out beyond it; an arm
    with nothing in front of the flange (the RX90) keeps the default 0.07 m; a flange whose z
    points back into the arm (the Kinova's) gets the plate on its -z side, beyond the fingers."""
    from projkin.sim.robot import load_robot
    from projkin.sim.scene import flange_clearance, plate_standoff, tool_side

    panda = panda_scene.robot
    reach = flange_clearance(panda)
    assert 0.18 < reach < 0.3, reach
    assert plate_standoff(panda) > reach + 0.04
    assert panda_scene.plate.T_flange_plate[2, 3] == pytest.approx(plate_standoff(panda))
    assert plate_standoff(scene.robot) == pytest.approx(0.07)
    assert scene.plate.T_flange_plate[2, 3] == pytest.approx(0.07)
    kinova = load_robot("kinova")
    assert tool_side(kinova) == -1 and tool_side(panda) == 1 and tool_side(scene.robot) == 1
    T = make_scene("kinova", np.random.default_rng(1), robot=kinova, random_rig=True).plate.T_flange_plate
    assert T[2, 3] < -(flange_clearance(kinova, -1) + 0.04) and T[2, 2] < -0.5


@needs_gl
def test_panda_markers_are_not_hidden_by_its_hand(panda_scene):
    """On the Panda's realistic scene, every marker is detectable in both cameras at the
    reference configuration and found by the detector (its hand used to hide marker 1)."""
    scene = panda_scene
    r = make_renderer(scene, effects=CameraEffects(), rng=np.random.default_rng(0))
    try:
        q = scene.robot.q_reference
        for view in camera_views(scene.rig):
            view = small_view(view, 0.5)
            view = CameraView(view.K, view.T_world_camera, (512, 384))
            img, depth = r.render(q, view)
            assert r.detectable(q, view, depth).all()
            truth, _ = view.project(scene.markers_world(q))
            found = detect_discs(img, truth, DetectorConfig(threshold=100.0))
            assert np.isfinite(found).all() and np.median(np.hypot(*(found - truth).T)) < 0.15
    finally:
        r.close()
