"""The lab's metric report shows the cameras in the robot's frame (metres, with their standard
deviations and, on the simulator, their errors), and downloads them as `projkin export` writes them."""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np
import pytest

pytest.importorskip("viser")

from helpers.lab import fitted_lab, run_metric


@pytest.mark.slow  # a fit and a metric upgrade in the lab: 10–20 s on a shared machine
def test_metric_report_and_camera_downloads():

    lab = fitted_lab(seed=0)
    run_metric(lab)
    md = lab.state.metric_md
    assert "Cameras in the robot's frame" in md and "base link" in md, md[-600:]
    chain, frame, std = lab.fitter.robot_frame
    truth = [lab.scene.rig.T_world_left, lab.scene.rig.T_world_right]
    for c in range(2):
        assert np.linalg.norm(frame.T_base_cam[c][:3, 3] - truth[c][:3, 3]) < 0.02  # metres
    assert std is not None and np.all(std["position_mm"] > 0)
    for kind in ("cameras_tf", "cameras_urdf", "cameras_opencv", "cameras_ros"):
        lab.transfer.download(kind, None)
    files = {name: content for _, name, content in lab.transfer.pop_downloads()}
    tf = json.loads(files["cameras_tf.json"])
    assert [f["child"] for f in tf] == ["left_optical_frame", "right_optical_frame"]
    assert np.allclose(tf[0]["translation"], frame.T_base_cam[0][:3, 3])
    assert b'<robot name="projkin_cameras">' in files["cameras.urdf"]
    for name in ("cameras_opencv.zip", "cameras_ros.zip"):
        with zipfile.ZipFile(io.BytesIO(files[name])) as z:
            assert sorted(z.namelist()) == ["left.yaml", "right.yaml"]
    lab.close()
