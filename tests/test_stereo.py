"""Projective stereo: F, canonical cameras, triangulation, conditioning, projection."""

import numpy as np
import pytest

from projkin.geometry import stereo


def look_at(eye, target, up=(0.0, 0.0, 1.0)):
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return np.c_[R, -R @ eye]


@pytest.fixture
def rig():
    rng = np.random.default_rng(0)
    K = np.array([[1100.0, 0, 500], [0, 1100, 380], [0, 0, 1]])
    P1 = K @ look_at(np.array([-2.0, -0.2, 0.5]), np.zeros(3))
    P2 = K @ look_at(np.array([-2.0, 0.3, 0.6]), np.zeros(3))
    X = np.c_[rng.uniform(-0.4, 0.4, size=(60, 3)), np.ones(60)]
    return P1, P2, X


def test_fundamental_and_canonical_cameras_reproduce_images(rig):
    P1, P2, X = rig
    x1, x2 = stereo.project(P1, X), stereo.project(P2, X)
    F, inliers = stereo.fundamental_from_points(x1, x2)
    assert inliers.all()
    assert np.abs(stereo.sampson_distances(F, x1, x2)).max() < 1e-6
    Pl, Pr = stereo.canonical_cameras(F)
    Y = stereo.triangulate(Pl, Pr, x1, x2)
    assert np.abs(stereo.project(Pl, Y) - x1).max() < 1e-6
    assert np.abs(stereo.project(Pr, Y) - x2).max() < 1e-6


def test_fundamental_is_robust_to_a_few_gross_outliers(rig):
    P1, P2, X = rig
    rng = np.random.default_rng(1)
    x1 = stereo.project(P1, X) + 0.1 * rng.normal(size=(60, 2))
    x2 = stereo.project(P2, X) + 0.1 * rng.normal(size=(60, 2))
    x2[:3] += 40.0
    F, inliers = stereo.fundamental_from_points(x1, x2)
    assert not inliers[:3].any() and inliers[3:].mean() > 0.9
    assert np.median(np.abs(stereo.sampson_distances(F, x1[3:], x2[3:]))) < 0.2


def test_conditioning_gives_zero_centroid_and_unit_covariance(rig):
    P1, P2, X = rig
    x1, x2 = stereo.project(P1, X), stereo.project(P2, X)
    Pl, Pr = stereo.canonical_cameras(stereo.fundamental_from_points(x1, x2)[0])
    Y = stereo.triangulate(Pl, Pr, x1, x2)
    G = stereo.conditioning_transform(Y, Pl)
    Z = Y @ G.T
    assert np.all(Z[:, 3] > 0)
    Z = Z[:, :3] / Z[:, 3:]
    assert np.allclose(Z.mean(0), 0, atol=1e-9)
    assert np.allclose(np.cov(Z.T), np.eye(3), atol=1e-6)
    # Cameras transform contragrediently: the images do not change.
    assert np.abs(stereo.project(Pr @ np.linalg.inv(G), Y @ G.T) - x2).max() < 1e-6


def test_projection_of_several_cameras_and_shapes(rig):
    P1, P2, X = rig
    both = stereo.project(np.stack([P1, P2]), X.reshape(6, 10, 4))
    assert both.shape == (2, 6, 10, 2)
    assert np.allclose(both[1].reshape(-1, 2), stereo.project(P2, X))


@pytest.mark.parametrize(
    "x1, x2, match",
    [
        (np.zeros((5, 2)), np.zeros((5, 2)), "at least 8"),
        (np.zeros((9, 3)), np.zeros((9, 2)), "shape"),
        (np.full((9, 2), np.nan), np.zeros((9, 2)), "NaN"),
        (np.zeros((9, 2)), np.zeros((10, 2)), "differ"),
    ],
)
def test_bad_input_raises(x1, x2, match):
    with pytest.raises(ValueError, match=match):
        stereo.fundamental_from_points(x1, x2)


def test_camera_shape_checked():
    with pytest.raises(ValueError, match="camera"):
        stereo.triangulate(np.eye(3), np.eye(3, 4), np.zeros((2, 2)), np.zeros((2, 2)))


def test_fundamental_on_a_small_volume_with_ten_percent_outliers():
    # Trial-motion geometry: markers in a small volume, 10 % gross outliers (15-50 px) in one
    # image. A robust start alone (MAGSAC) was measured to leave clean points pixels off their
    # epipolar lines here; the clean points must stay at the noise level.
    from projkin.sim.faults import corrupt_images
    from projkin.sim.scene import make_scene
    from projkin.sim.trials import make_trials

    rng = np.random.default_rng(5)
    t = make_trials(make_scene("rx90", rng=np.random.default_rng(1), random_rig=True), sigma=0.5,
                    rng=rng, truth=False)
    xl, xr = t.left.reshape(-1, 2), t.right.reshape(-1, 2)
    bad, outlier, _ = corrupt_images(xr, rng, outliers=0.1, missing=0.0)
    F, inliers = stereo.fundamental_from_points(xl, bad, threshold_px=3.0)
    d = np.abs(stereo.sampson_distances(F, xl[~outlier], xr[~outlier]))
    assert np.percentile(d, 90) < 1.5 and d.max() < 3.0
    assert inliers[~outlier].mean() > 0.97
    F_clean, _ = stereo.fundamental_from_points(xl, xr, threshold_px=3.0)
    d_clean = np.abs(stereo.sampson_distances(F_clean, xl, xr))
    assert np.percentile(d, 90) < 1.3 * np.percentile(d_clean, 90)
