"""σ means the same on every kind of image: the noise, in pixels per coordinate, of the marker
centres the detector finds. A fit's residual (a detection against a perfect prediction, two
coordinates) is then σ√2, on realistic disc images, ArUco images and flat ones alike."""

from __future__ import annotations

import numpy as np
import pytest
from helpers.gl import needs_gl

from projkin.sim.render.marker_noise import MarkerNoise


def test_marker_noise_splits_sigma_between_the_floor_and_the_jitter():
    noise = MarkerNoise(0.03)
    assert noise.jitter_px(0.5) == pytest.approx(np.sqrt(0.5**2 - 0.03**2))
    assert noise.jitter_px(0.02) == 0.0  # below the floor: nothing to add
    assert noise.effective_px(0.02) == 0.03 and noise.effective_px(0.1) == 0.1
    assert noise.honours(0.1) and not noise.honours(0.0)
    assert noise.notice(0.1) == "" and "0.030 px" in noise.notice(0.0)
    with pytest.raises(ValueError, match="sigma_px"):
        noise.jitter_px(-1.0)
    with pytest.raises(ValueError, match="floor_px"):
        MarkerNoise(float("nan"))


def _lab_fit(sigma: float, renderer: str):
    from app.headless import run_until
    from app.lab import Lab
    from app.lab_state import CommandKind, LabSettings, Phase

    lab = Lab(LabSettings(robot="rx90", seed=1, sigma_px=sigma), animate=0, renderer=renderer)
    try:
        lab.push(CommandKind.RUN_TRIALS)
        run_until(lab, {Phase.TRIALS}, 120, "trial motions")
        lab.push(CommandKind.FIT)
        run_until(lab, {Phase.FITTING}, 120, "fit")
        assert lab.state.fit is not None, lab.state.status
        return lab.renderer.name, lab.state.fit.residual_rms_px, lab.render_notice, lab.effective_sigma_px
    finally:
        lab.close()


@needs_gl
@pytest.mark.slow
@pytest.mark.parametrize("sigma", [0.1, 0.5])
def test_lab_fit_residual_follows_sigma_on_realistic_images(sigma):
    """Before: 0.040 px at σ = 0.1 and at σ = 0.5 (σ reached only the flat images)."""
    name, residual, notice, effective = _lab_fit(sigma, "realistic")
    assert name == "realistic"
    assert residual == pytest.approx(sigma * np.sqrt(2), rel=0.25), residual
    assert notice == "" and effective == sigma


@pytest.mark.parametrize("sigma", [0.1, 0.5])
def test_lab_fit_residual_follows_sigma_on_flat_images(sigma):
    name, residual, _notice, _effective = _lab_fit(sigma, "flat")
    assert name == "flat"
    assert residual == pytest.approx(sigma * np.sqrt(2), rel=0.25), residual


@needs_gl
def test_realistic_images_below_their_floor_say_so(monkeypatch):
    """σ = 0 cannot be honoured on realistic images (the detector's own noise): the lab's status
    notice says what the markers' noise is instead."""
    from app.lab import Lab
    from app.lab_state import LabSettings

    lab = Lab(LabSettings(robot="rx90", seed=1, sigma_px=0.0), animate=0, renderer="realistic")
    try:
        lab.capture(lab.robot.q_reference)
        floor = lab.pipeline.marker_noise.floor_px
        assert 0.0 < floor < 0.08, floor
        assert "below the noise the detector finds" in lab.render_notice
        assert lab.effective_sigma_px == floor
    finally:
        lab.close()


@needs_gl
def test_aruco_recording_fits_to_sigma(tmp_path):
    """``python -m projkin.sim --images aruco --sigma 0.5``: the trials read back from its images
    fit to σ√2 (before: 0.016 px whatever σ)."""
    from projkin.estimation import calibrate
    from projkin.sim.__main__ import write_demo
    from projkin.vision.images import load_index, trials_from_images

    write_demo(str(tmp_path), sigma=0.5, positions=5, images="aruco")
    trials = trials_from_images(load_index(tmp_path / "images" / "index.json"))
    model = calibrate(trials, distortion="none")
    assert model.residual_rms_px == pytest.approx(0.5 * np.sqrt(2), rel=0.25), model.residual_rms_px
