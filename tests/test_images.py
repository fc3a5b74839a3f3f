"""projkin.vision.images and the ``detect`` / ``trials-from-images`` commands, on image folders the
simulator renders (discs and ArUco tags) and on the recorded ArUco folder; bad input of every kind
gives exit 2 with one ``error:`` line naming the file, and nothing is overwritten."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from helpers.cli import assert_error, run_projkin
from helpers.data import ARUCO, needs_aruco
from helpers.models import true_model
from projkin.vision import images
from projkin import io as pio
from projkin.sim.scene import make_scene


@pytest.fixture(scope="module")
def scene():
    return make_scene("rx90")


def write_folder(folder: Path, scene, kind: str, qs, joints) -> tuple[Path, np.ndarray]:
    """A projkin-images/1 folder rendered by the simulator; returns the index and the true images."""
    from projkin.sim.recording import record_images

    try:
        return record_images(folder, scene, qs, joints, kind=kind, rng=np.random.default_rng(0))
    except ValueError as e:
        if "GL context" in str(e):
            pytest.skip("ArUco plates need the realistic renderer (no GL context here)")
        raise


def trial_qs(scene, joints=(0, 2), offsets=(-0.3, 0.0, 0.3)):
    qs, js = [], []
    for j in joints:
        for d in offsets:
            q = scene.robot.q_reference.copy()
            q[j] += d
            qs.append(q)
            js.append(j)
    return qs, js


@pytest.fixture(scope="module")
def folders(tmp_path_factory, scene):
    """One rendered folder per marker kind, shared by the tests (rendering is the slow part)."""
    qs, js = trial_qs(scene)
    out = {}
    for kind in ("discs", "aruco"):
        try:
            out[kind] = (*write_folder(tmp_path_factory.mktemp(kind), scene, kind, qs, js), qs, js)
        except pytest.skip.Exception:
            out[kind] = None
    return out


@pytest.mark.parametrize("kind", ["discs", "aruco"])
def test_trials_from_images_keeps_identity(tmp_path, folders, scene, kind):
    if folders[kind] is None:
        pytest.skip("ArUco plates need the realistic renderer (no GL context here)")
    index, truth, qs, js = folders[kind]
    out = tmp_path / "trials.json"
    r = run_projkin("trials-from-images", index, "-o", out, "-q")
    assert r.returncode == 0, r.stderr
    assert "found" in r.stdout and f"written to {out}" in r.stdout
    t = pio.load_trials(out)
    assert t.n_samples == len(qs) and t.image_size == tuple(scene.rig.image_size)
    assert np.allclose(t.q, np.array(qs)) and list(t.joint) == js
    err = np.hypot(*(np.stack([t.left, t.right], axis=1) - truth).reshape(-1, 2).T)
    assert np.isfinite(err).mean() >= 0.95
    assert np.nanmax(err) < (0.5 if kind == "discs" else 1.0), err  # markers never swapped
    assert np.nanmedian(err) < (0.1 if kind == "discs" else 0.3)


def test_lost_marker_is_null(tmp_path, folders):
    import shutil

    src, truth, _, _ = folders["discs"]
    shutil.copytree(src.parent, tmp_path / "rec")
    index = tmp_path / "rec" / "index.json"
    # paint marker 2 out of the second left image
    img_path = index.parent / "img" / "left_001.png"
    img = cv2.imread(str(img_path), cv2.IMREAD_GRAYSCALE)
    u, v = np.round(truth[1, 0, 2]).astype(int)
    img[v - 25:v + 26, u - 25:u + 26] = 20
    cv2.imwrite(str(img_path), img)
    t = images.trials_from_images(images.load_index(index))
    assert np.isnan(t.left[1, 2]).all()
    assert np.isfinite(t.left[2, 2]).all() and np.hypot(*(t.left[2, 2] - truth[2, 0, 2])) < 0.5
    doc = pio.trials_to_json(t)
    assert doc["samples"][1]["left"][2] is None


@needs_aruco
def test_recorded_aruco_folder(tmp_path):
    out = tmp_path / "trials.json"
    r = run_projkin("trials-from-images", ARUCO / "index.json", "-o", out)
    assert r.returncode == 0, r.stderr
    assert "[trials-from-images] 42/42 pairs" in r.stderr
    t = pio.load_trials(out)
    truth = json.loads((ARUCO / "truth.json").read_text())["samples"]
    ref = np.array([[s["left"], s["right"]] for s in truth], float)
    err = np.hypot(*(np.stack([t.left, t.right], axis=1) - ref).reshape(-1, 2).T)
    assert np.isfinite(err).mean() >= 0.95 and np.nanmedian(err) <= 0.2


@pytest.fixture
def sentinel(tmp_path) -> Path:
    out = tmp_path / "out" / "trials.json"
    out.parent.mkdir()
    out.write_text("sentinel\n")
    return out


def index_doc(tmp_path: Path, n_images: int = 1, **changes) -> Path:
    (tmp_path / "img").mkdir(exist_ok=True)
    img = np.zeros((60, 80), np.uint8)
    samples = []
    for k in range(n_images):
        for cam in ("left", "right"):
            cv2.imwrite(str(tmp_path / "img" / f"{cam}{k}.png"), img)
        samples.append({"q": [0.0, 0.1 * k], "joint": 0, "left": f"img/left{k}.png", "right": f"img/right{k}.png"})
    doc = {"format": "projkin-images/1", "n_markers": 3, "markers": {"aruco": "DICT_4X4_50", "ids": [1, 2, 3]},
           "samples": samples}
    doc.update(changes)
    path = tmp_path / "index.json"
    path.write_text(json.dumps(doc))
    return path


def test_missing_and_unreadable_images_are_named(tmp_path, sentinel):
    index = index_doc(tmp_path, 2)
    (tmp_path / "img" / "right1.png").unlink()
    assert_error(run_projkin("trials-from-images", index, "-o", sentinel), "right1.png", "not found")
    assert sentinel.read_text() == "sentinel\n"
    (tmp_path / "img" / "right1.png").write_bytes(b"\x89PNG garbage")
    assert_error(run_projkin("trials-from-images", index, "-o", sentinel), "right1.png", "cannot read the image")
    assert sentinel.read_text() == "sentinel\n" and os.listdir(sentinel.parent) == [sentinel.name]


@pytest.mark.parametrize("change, fragment", [
    ({"format": "projkin-trials/1"}, "format"),
    ({"markers": {"aruco": "DICT_NOPE", "ids": [1, 2, 3]}}, "unknown ArUco dictionary"),
    ({"markers": {"aruco": "DICT_4X4_50", "ids": [1, 2]}}, "ids"),
    ({"markers": {"aruco": "DICT_4X4_50", "ids": [1, 1, 2]}}, "repeated tag id"),
    ({"markers": {"circles": {}}}, "markers"),
    ({"markers": {"blobs": {"left": [[1, 2], [3, 4], [5, 6]]}}}, "right"),
    ({"samples": []}, "samples"),
])
def test_bad_index(tmp_path, sentinel, change, fragment):
    index = index_doc(tmp_path, **change)
    assert_error(run_projkin("trials-from-images", index, "-o", sentinel), str(index), fragment)
    assert sentinel.read_text() == "sentinel\n"


def test_all_markers_lost_is_an_error_and_writes_nothing(tmp_path, sentinel):
    index = index_doc(tmp_path, 2)
    # -q: an error found after detection follows the progress lines
    assert_error(run_projkin("trials-from-images", index, "-o", sentinel, "-q"), "not written")
    assert sentinel.read_text() == "sentinel\n"
    assert_error(run_projkin("trials-from-images", index, "-o", tmp_path / "nodir" / "t.json"), "does not exist")


def test_detect_blobs_with_the_model_and_tags(tmp_path, scene, folders):
    index, truth, qs, _ = folders["discs"]
    model = tmp_path / "model.json"
    pio.save_model(true_model(scene), model)
    left, right = index.parent / "img" / "left_000.png", index.parent / "img" / "right_000.png"
    q = ",".join(f"{v:.12g}" for v in qs[0])
    assert q.startswith("-")  # a negative first reading needs --q=...
    r = run_projkin("detect", left, right, "--n-markers", 4, "--model", model, f"--q={q}")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    found = np.array([out["left"], out["right"]], float)
    assert np.hypot(*(found - truth[0]).reshape(-1, 2).T).max() < 0.5
    assert_error(run_projkin("detect", left, right, "--n-markers", 4), "--model")
    assert_error(run_projkin("detect", left, right, "--n-markers", 3, "--model", model, f"--q={q}"), "markers")
    assert_error(run_projkin("detect", left, right, "--n-markers", 4, "--model", model, "--q", "1,2"), "--q")
    assert_error(run_projkin("detect", left, right, "--n-markers", 2, "--aruco", "DICT_4X4_50", "--ids", "3"), "--ids")
    assert_error(run_projkin("detect", left, tmp_path / "none.png", "--n-markers", 1, "--aruco", "DICT_4X4_50",
                             "--ids", "3"), "none.png", "not found")
    r = run_projkin("detect", left, right, "--n-markers", 2, "--aruco", "DICT_4X4_50", "--ids", "3,7")
    assert r.returncode == 0 and json.loads(r.stdout) == {"left": [None, None], "right": [None, None]}
