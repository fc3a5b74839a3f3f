"""The lab on the realistic renderer: its captures are MuJoCo images in which the pipeline detects
the markers (perspective-corrected discs), and the View option switches to the flat renderer."""

from __future__ import annotations

import numpy as np
import pytest
from helpers.gl import needs_gl

from app.lab import Lab
from app.lab_state import LabSettings

pytestmark = pytest.mark.gl  # every test renders with the realistic renderer


@needs_gl
def test_lab_captures_realistic_images_and_switches_to_flat(monkeypatch):
    monkeypatch.setattr(Lab, "renderer_kind", "realistic")
    lab = Lab(LabSettings(robot="rx90", seed=1, sigma_px=0.0))  # the render, no σ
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


def test_lab_falls_back_to_smaller_then_flat_when_the_realistic_pairs_are_too_slow(monkeypatch):
    """A crowded server: pairs slower than the budget step the lab down to half-size realistic
    images (the markers still found to a fraction of a pixel), then to flat, with notices."""
    monkeypatch.setattr(Lab, "renderer_kind", "realistic")
    lab = Lab(LabSettings(robot="rx90", seed=1, sigma_px=0.0))  # the render, no σ
    try:
        if lab.renderer.name != "realistic":
            pytest.skip("no realistic renderer here")
        lab.render_budget_s = 1e-6
        q = lab.robot.q_reference
        truth = np.stack(lab.scene.rig.project(lab.scene.markers_world(q)))
        for _ in range(5):
            lab.capture(q)
        assert lab.render_level == "realistic, smaller" and "half size" in lab.render_notice
        frame = lab.capture(q)
        assert frame.images.shape == (2, lab.image_size[1], lab.image_size[0])
        err = np.linalg.norm(frame.detections - truth, axis=-1)
        assert np.isfinite(err).all() and np.median(err) < 0.3, err
        for _ in range(5):
            lab.capture(q)
        assert lab.render_level == "flat" and "flat images" in lab.render_notice
        bodies = [body for _, _, body in lab.pop_notices()]
        assert any("half size" in b for b in bodies) and any("flat images" in b for b in bodies)
    finally:
        lab.close()


@needs_gl
def test_live_mode_keeps_the_detections_of_full_quality(monkeypatch):
    """The live GUI's renderer (the frame at half resolution, the plate at full): the same
    detections as full quality to within a few hundredths of a pixel."""
    monkeypatch.setattr(Lab, "renderer_kind", "realistic")
    lab = Lab(LabSettings(robot="rx90", seed=1, sigma_px=0.0))  # the render, no σ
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


def test_labs_render_realistic_images_from_any_thread(monkeypatch):
    """The server steps labs on a pool of threads: a lab built on one thread captures on others
    (a GL context is current in one thread at a time; the lab keeps all GL work on one). A lab
    that rebuilds its renderer (the live GUI's samples = 0) leaves the other labs' images intact."""
    import concurrent.futures

    monkeypatch.setattr(Lab, "renderer_kind", "realistic")
    labs = [Lab(LabSettings(robot="rx90", seed=1)), Lab(LabSettings(robot="ur5", seed=2))]
    try:
        for lab in labs:
            lab.render_samples = 0  # rebuilt (old renderer closed) at its first capture

        def capture(k):
            lab = labs[k % 2]
            q = lab.robot.q_reference
            truth = np.stack(lab.scene.rig.project(lab.scene.markers_world(q)))
            return np.linalg.norm(lab.capture(q).detections - truth, axis=-1)

        # As the loop does: each lab once per round, the two at once, on a different thread
        # every round (never one lab on two threads at once).
        threads = [concurrent.futures.ThreadPoolExecutor(max_workers=1) for _ in range(2)]
        errors = []
        try:
            for rnd in range(3):
                futures = [threads[(k + rnd) % 2].submit(capture, k) for k in range(2)]
                errors += [f.result() for f in futures]
        finally:
            for t in threads:
                t.shutdown()
        for err in errors:
            assert np.isfinite(err).all() and np.median(err) < 0.3, err
        assert all(lab.renderer.name == "realistic" for lab in labs)
    finally:
        for lab in labs:
            lab.close()
