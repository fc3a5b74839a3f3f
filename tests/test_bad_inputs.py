"""The CLI contract under hostile images, models and readings: image sizes read from the header
and capped before decoding, decoder noise kept off stderr, image paths held inside the index's
folder, unusable operators refused at load naming the file, killed writers' temporary files
removed, and an impossible joint jump answered with a stop."""

from __future__ import annotations

import json
import os
import struct
import time
import zlib
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from helpers.cli import assert_error, run_projkin
from helpers.models import projective_model

from projkin import io as pio
from projkin.cli.servo import servo_answer
from projkin.control.safety import MAX_JOINT_JUMP, TimeStamps
from projkin.io.output import remove_stale_temps, write_output
from projkin.vision import images


def _png_header(width: int, height: int) -> bytes:
    """A PNG that declares width × height 1-bit pixels (its data is a few bytes)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    ihdr = struct.pack(">IIBBBBB", width, height, 1, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b"")


def _small_png(tmp_path, name="ok.png") -> bytes:
    ok, buf = cv2.imencode(".png", np.random.default_rng(0).integers(0, 255, (64, 80), dtype=np.uint8))
    assert ok
    (tmp_path / name).write_bytes(buf.tobytes())
    return buf.tobytes()


def test_image_caps_checked_from_the_header_before_decoding(tmp_path):
    big = tmp_path / "big.png"
    big.write_bytes(_png_header(30000, 30000))  # 900 megapixels in 100 bytes
    assert images.image_size(big) == (30000, 30000)
    with pytest.raises(ValueError, match=f"30000x30000 pixels, more than the cap of {images.MAX_IMAGE_PIXELS}"):
        images.read_image(big)  # refused from the header (decoding it took 16 s and 3.9 GB)
    huge = tmp_path / "huge.png"
    with open(huge, "wb") as f:  # a sparse 300 MB file behind a PNG header: never read
        f.write(_png_header(100, 100))
        f.truncate(300 * 2**20)
    with pytest.raises(ValueError, match="bytes per image file"):
        images.read_image(huge)
    _small_png(tmp_path)
    assert images.read_image(tmp_path / "ok.png").shape == (64, 80)


def test_a_truncated_image_is_one_error_line_without_decoder_noise(tmp_path, capfd):
    data = _small_png(tmp_path)
    (tmp_path / "cut.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="cut.png: cannot read the image") as e:
        images.read_image(tmp_path / "cut.png")
    assert capfd.readouterr().err == ""  # libpng's own message went into the error, not to stderr
    assert "\n" not in str(e.value)
    r = run_projkin("detect", tmp_path / "cut.png", tmp_path / "ok.png", "--n-markers", 1, "--aruco", "DICT_4X4_50",
                    "--ids", 0)
    assert_error(r, "cut.png")
    (tmp_path / "big.png").write_bytes(_png_header(30000, 30000))
    r = run_projkin("detect", tmp_path / "big.png", tmp_path / "ok.png", "--n-markers", 1, "--aruco", "DICT_4X4_50",
                    "--ids", 0)
    assert_error(r, "big.png", "cap")


@pytest.mark.parametrize("name", ["../outside.png", "/etc/passwd", "img/../../outside.png"])
def test_image_paths_outside_the_index_folder_are_refused(tmp_path, name):
    folder = tmp_path / "rec"
    folder.mkdir()
    _small_png(tmp_path, "outside.png")
    index = {"format": "projkin-images/1", "n_markers": 1, "markers": {"aruco": "DICT_4X4_50", "ids": [0]},
             "samples": [{"q": [0.0], "joint": 0, "left": name, "right": "r.png"}]}
    (folder / "index.json").write_text(json.dumps(index))
    with pytest.raises(ValueError, match=r"samples\[0\]\.left.*outside the index's folder"):
        images.load_index(folder / "index.json")


def test_unusable_operators_are_refused_at_load_naming_the_file(tmp_path):
    obj = pio.model_to_json(projective_model())
    for name, change in (("zero", lambda H: [[0.0] * 4] * 4),
                         ("huge", lambda H: (np.asarray(H) * 1e300).tolist()),
                         ("overflow", lambda H: (np.asarray(H) * 1e90).tolist())):
        bad = dict(obj, operators=[change(H) if i == 2 or name == "overflow" else H
                                   for i, H in enumerate(obj["operators"])])
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps(bad))
        with pytest.raises(ValueError, match=rf"{name}.json: operators\[\d\]"):
            pio.load_model(path)
    path.write_text(json.dumps(obj))
    pio.load_model(path)  # the model itself loads


def test_killed_writers_temporary_files_are_removed(tmp_path):
    target = tmp_path / "model.json"
    dead = tmp_path / ".model.json.999999999.abcd1234.tmp"  # a pid no process has
    live = tmp_path / f".model.json.{os.getpid()}.abcd1234.tmp"  # this writer's, mid-write
    old = tmp_path / ".model.json.k3j4h5g6.tmp"  # an older version's name, an hour old
    fresh = tmp_path / ".model.json.p0o9i8u7.tmp"
    other = tmp_path / ".trials.json.999999999.abcd1234.tmp"  # another file's
    for p in (dead, live, old, fresh, other):
        p.write_text("{")
    os.utime(old, (time.time() - 3600, time.time() - 3600))
    write_output(target, "{}")
    assert target.read_text() == "{}"
    assert not dead.exists() and not old.exists()
    assert live.exists() and fresh.exists() and other.exists()
    assert remove_stale_temps(target) == []
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")) == sorted(
        [live.name, fresh.name, other.name])


def test_an_impossible_joint_jump_stops_the_arm_with_a_reason():
    n, M = 3, 1

    class FullSpeed:  # a servo that always wants to move
        config = SimpleNamespace(dt=0.1, max_qdot=1.0, q_lower=None, q_upper=None)
        held = 0

        def step(self, q, left, right, t=None, t_image=None):
            return SimpleNamespace(qdot=np.ones(n), error_px=5.0, converged=False)

        def hold(self):
            self.held += 1

    servo, stamps = FullSpeed(), TimeStamps()

    def line(q, t):
        return json.dumps({"q": q, "left": [[1.0, 2.0]], "right": [[3.0, 4.0]], "t": t})

    first = servo_answer(servo, line([0.0, 0.1, 0.2], 0.0), "line 1", n, M, stamps)
    assert first["qdot"] == [1.0, 1.0, 1.0] and "error" not in first
    jump = servo_answer(servo, line([100.0, 100.1, 100.2], 0.1), "line 2", n, M, stamps)
    assert jump["qdot"] == [0.0] * n and "jumped" in jump["error"] and "joint" in jump["error"], jump
    assert servo.held == 1
    # A second reading there is served (the arm was moved, not glitched), and a wrap of 2π passes.
    assert servo_answer(servo, line([100.0, 100.1, 100.2], 0.2), "line 3", n, M, stamps)["qdot"] == [1.0] * n
    wrapped = servo_answer(servo, line([100.0 - 2 * np.pi, 100.1, 100.2], 0.3), "line 4", n, M, stamps)
    assert "error" not in wrapped and MAX_JOINT_JUMP > 2 * np.pi


def _trials_doc(n_joints: int, n_samples: int, n_markers: int = 3) -> dict:
    pts = [[100.0 + 10 * i, 200.0] for i in range(n_markers)]
    return {"format": "projkin-trials/1", "image_size": [1024, 768], "n_markers": n_markers,
            "samples": [{"q": [0.01 * s] * n_joints, "joint": 0, "left": pts, "right": pts}
                        for s in range(n_samples)]}


def test_caps_on_joints_markers_and_samples_name_the_cap(tmp_path):
    from projkin.io import CLI_CAPS, Caps

    with pytest.raises(ValueError, match=rf"samples\[0\]\.q: 33 joints, more than the cap of {CLI_CAPS.joints}"):
        pio.trials_from_json(_trials_doc(33, 1), "t.json")
    with pytest.raises(ValueError, match=r"t.json: samples: 5 samples, more than the cap of 4"):
        pio.trials_from_json(_trials_doc(6, 5), "t.json", Caps(samples=4))
    with pytest.raises(ValueError, match=r"n_markers: 300 markers, more than the cap of 256"):
        pio.trials_from_json(_trials_doc(6, 1, n_markers=300), "t.json")
    obj = pio.model_to_json(projective_model())
    (tmp_path / "m.json").write_text(json.dumps({**obj, "n_joints": 40}))
    with pytest.raises(ValueError, match=r"m.json: n_joints: 40 joints, more than the cap of 32"):
        pio.load_model(tmp_path / "m.json")
    (tmp_path / "t.json").write_text(json.dumps(_trials_doc(40, 10)))
    r = run_projkin("calibrate", tmp_path / "t.json", "-o", tmp_path / "out.json")
    assert_error(r, "t.json", "40 joints", "cap")
    assert not (tmp_path / "out.json").exists()


def test_the_lab_takes_uploads_within_its_own_caps():
    pytest.importorskip("viser")
    from app.lab import Lab
    from app.lab.transfer import LAB_CAPS
    from app.lab_state import LabSettings

    lab = Lab(LabSettings(seed=0), animate=0)
    try:
        data = json.dumps(_trials_doc(LAB_CAPS.joints + 1, 10)).encode()
        cap = rf"up.json: samples\[0\]\.q: 13 joints, more than the cap of {LAB_CAPS.joints}"
        with pytest.raises(ValueError, match=cap):
            lab.transfer.load_trials("up.json", data)
        many = json.dumps(_trials_doc(6, LAB_CAPS.samples + 1)).encode()  # ~0.6 MB: well under the byte limit
        with pytest.raises(ValueError, match="more than the cap of 2000 samples"):
            lab.transfer.load_trials("up.json", many)
        # markers weigh on a fit as their square: a 64-marker upload at the samples' cap would
        # run past the fit's time limit
        wide = json.dumps(_trials_doc(6, 10, n_markers=LAB_CAPS.markers + 1)).encode()
        with pytest.raises(ValueError, match=f"{LAB_CAPS.markers + 1} markers, more than the cap of 16 markers"):
            lab.transfer.load_trials("up.json", wide)
        assert lab.state.trials is None
    finally:
        lab.close()


def test_an_integer_beyond_any_float_in_the_uncertainty_block_is_refused_naming_the_file(tmp_path):
    from projkin.estimation.calibration import calibrate
    from projkin.sim.scene import make_scene
    from projkin.sim.trials import make_trials

    t = make_trials(make_scene("rx90"), span=0.6, n_positions=5, sigma=0.1, rng=np.random.default_rng(0), truth=False)
    obj = pio.model_to_json(calibrate(t))
    assert "uncertainty" in obj
    for key in ("markers", "camera_basis"):
        bad = json.loads(json.dumps(obj))
        bad["uncertainty"][key][0][0] = 10**400  # found by benchmarks/faults.py: "internal: OverflowError"
        (tmp_path / "m.json").write_text(json.dumps(bad))
        with pytest.raises(ValueError, match=rf"m.json: uncertainty.{key}: expected a \(nested\) list of numbers"):
            pio.load_model(tmp_path / "m.json")
