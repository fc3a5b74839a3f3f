"""The lab on the realistic renderer: its captures are MuJoCo images in which the pipeline detects
the markers (perspective-corrected discs), and the View option switches to the flat renderer."""

from __future__ import annotations

import numpy as np
import pytest

from app.lab import Lab
from app.lab_state import LabSettings
from projkin.sim.render.realistic import gl_available

GL_OK, GL_WHY = gl_available()


@pytest.mark.skipif(not GL_OK, reason=f"no GL context: {GL_WHY}")
def test_lab_captures_realistic_images_and_switches_to_flat(monkeypatch):
    monkeypatch.setattr(Lab, "renderer_kind", "realistic")
    lab = Lab(LabSettings(robot="rx90", seed=1))
    try:
        assert lab.renderer.name == "realistic"
        q = lab.robot.q_reference
        frame = lab.capture(q)
        truth = np.stack(lab.scene.rig.project(lab.scene.markers_world(q)))
        err = np.linalg.norm(frame.detections - truth, axis=-1)
        assert np.isfinite(err).all() and np.median(err) < 0.1, err
        # a realistic image has a lit floor and arm: far more mid-gray pixels than the flat one
        assert np.mean((frame.images > 60) & (frame.images < 200)) > 0.2
        lab.renderer_kind = "flat"  # what the GUI's "Camera images" option sets
        frame = lab.capture(q)
        assert lab.renderer.name == "flat"
        assert np.mean((frame.images > 60) & (frame.images < 200)) < 0.2
    finally:
        lab.close()


def test_lab_falls_back_to_flat_when_the_realistic_pairs_are_too_slow(monkeypatch):
    """A crowded server: pairs slower than the budget switch the lab to flat with a notice."""
    monkeypatch.setattr(Lab, "renderer_kind", "realistic")
    lab = Lab(LabSettings(robot="rx90", seed=1))
    try:
        if lab.renderer.name != "realistic":
            pytest.skip("no realistic renderer here")
        lab.render_budget_s = 1e-6
        for _ in range(6):
            lab.capture(lab.robot.q_reference)
        assert lab.renderer.name == "flat"
        assert any("switched to the flat renderer" in body for _, _, body in lab.pop_notices())
    finally:
        lab.close()


@pytest.mark.skipif(not GL_OK, reason=f"no GL context: {GL_WHY}")
def test_live_mode_keeps_the_detections_of_full_quality(monkeypatch):
    """The live GUI's renderer (the frame at half resolution, the plate at full): the same
    detections as full quality to within a few hundredths of a pixel."""
    monkeypatch.setattr(Lab, "renderer_kind", "realistic")
    lab = Lab(LabSettings(robot="rx90", seed=1))
    try:
        q = lab.robot.q_reference
        full = lab.capture(q).detections
        lab.render_background_scale = 0.5
        live = lab.capture(q)
        assert lab.renderer.background_scale == 0.5
        assert np.isfinite(live.detections).all()
        assert np.median(np.linalg.norm(live.detections - full, axis=-1)) < 0.05
    finally:
        lab.close()
