"""projkin.io: round trips, the recorded data, and a clear ValueError for every kind of bad file."""

from __future__ import annotations

import copy
import json
import os
from pathlib import Path

import numpy as np
import pytest
from helpers.data import RECORDED, needs_recorded

from projkin import io as pio
from projkin.model import JointReport, ProjectiveModel
from projkin.trials import TrialData

# ------------------------------------------------------------------------------------------------
# Small valid documents to break one field at a time


def trials_doc(n_joints: int = 2, n_markers: int = 3, per_joint: int = 3) -> dict:
    """A valid projkin-trials/1 document: `per_joint` samples per joint plus one free sample."""
    rng = np.random.default_rng(0)
    ref = [0.1 * (i + 1) for i in range(n_joints)]
    samples = []
    for j in range(n_joints):
        for k in range(per_joint):
            q = list(ref)
            q[j] += 0.2 * (k - 1)
            pts = rng.uniform(100, 900, (2, n_markers, 2)).tolist()
            samples.append({"q": q, "joint": j, "left": pts[0], "right": pts[1]})
    pts = rng.uniform(100, 900, (2, n_markers, 2)).tolist()
    samples.append({"q": [0.0] * n_joints, "joint": None, "left": pts[0], "right": [None] + pts[1][1:]})
    return {"format": "projkin-trials/1", "image_size": [1024, 768], "n_markers": n_markers,
            "reference_q": ref, "samples": samples}


def model_with_every_field(n_joints: int = 3, n_markers: int = 4, seed: int = 1) -> ProjectiveModel:
    """A random model with every optional field set (outliers, joint reports, warnings, ...)."""
    rng = np.random.default_rng(seed)
    return ProjectiveModel(
        operators=rng.normal(size=(n_joints, 4, 4)),
        markers=np.c_[rng.normal(size=(n_markers, 3)), np.ones(n_markers)],
        P_left=np.c_[np.eye(3), np.zeros(3)],
        P_right=rng.normal(size=(3, 4)),
        image_size=(640, 480),
        residual_rms_px=0.1234567890123,
        per_joint_rms_px=[0.1 + i / 7 for i in range(n_joints)],
        n_outliers=2,
        outliers=[[3, 1, 0], [7, 2, 1]],
        joints=[JointReport(i, 9, 0.3 + i / 3, float("nan") if i == 1 else 0.1, i == 2) for i in range(n_joints)],
        warnings=["joint 2: rank deficient", "ünïcode ok"],
        reference_q=np.linspace(-1, 1, n_joints),
        n_observations=432,
    )


def write(tmp_path: Path, obj, name: str = "f.json") -> Path:
    p = tmp_path / name
    p.write_text(obj if isinstance(obj, str) else json.dumps(obj), encoding="utf-8")
    return p


def strict_json(path: Path):
    """Parse as standard JSON: NaN/Infinity tokens are not JSON."""
    def no_constant(name):
        raise AssertionError(f"non-standard JSON constant {name} written")

    return json.loads(path.read_text(encoding="utf-8"), parse_constant=no_constant)


# ------------------------------------------------------------------------------------------------
# Round trips


def test_trials_round_trip(tmp_path):
    doc = trials_doc()
    doc["robot"] = "test arm"  # unknown fields are allowed and kept
    t = pio.trials_from_json(doc, "doc")
    assert t.q.shape == (7, 2) and t.left.shape == (7, 3, 2)
    assert t.joint.tolist() == [0, 0, 0, 1, 1, 1, -1]
    assert np.isnan(t.right[6, 0]).all() and np.isfinite(t.left[6]).all()
    assert t.meta == {"robot": "test arm"}

    path = tmp_path / "t.json"
    pio.save_trials(t, path)
    back = pio.load_trials(path)
    np.testing.assert_array_equal(back.q, t.q)  # repr precision: exact
    np.testing.assert_array_equal(back.left, t.left)
    np.testing.assert_array_equal(back.right, t.right)
    np.testing.assert_array_equal(back.joint, t.joint)
    np.testing.assert_array_equal(back.reference_q, t.reference_q)
    assert back.image_size == (1024, 768) and back.meta == {"robot": "test arm"}
    written = strict_json(path)
    assert written["samples"][6]["joint"] is None and written["samples"][6]["right"][0] is None
    assert pio.trials_to_json(back) == written


def test_trials_from_arrays_with_numpy_meta(tmp_path):
    """Data built in code (the simulator) saves with plain JSON types."""
    t = pio.trials_from_json(trials_doc(), "doc")
    t2 = TrialData(image_size=(np.int64(1024), np.int64(768)), q=t.q.astype(np.float32).astype(float),
                   joint=t.joint.astype(np.int32), left=t.left, right=t.right, reference_q=None,
                   meta={"sigma": np.float64(0.1), "T": np.eye(2), "skip": object()})
    path = tmp_path / "t.json"
    pio.save_trials(t2, path)
    back = strict_json(path)
    assert "reference_q" not in back
    assert back["sigma"] == 0.1 and back["T"] == [[1.0, 0.0], [0.0, 1.0]] and "skip" not in back
    assert pio.load_trials(path).reference_q is None


def test_model_round_trip(tmp_path):
    m = model_with_every_field()
    path = tmp_path / "m.json"
    pio.save_model(m, path)
    doc = strict_json(path)
    for key in ("format", "n_joints", "n_markers", "operators", "markers", "P_left", "P_right",
                "residual_rms_px", "per_joint_rms_px", "n_outliers", "outliers", "joints", "warnings",
                "image_size", "reference_q", "n_observations"):
        assert key in doc, key
    assert doc["format"] == "projkin-model/1" and doc["joints"][1]["rms_free_px"] is None
    assert all(type(v) is float for row in doc["P_right"] for v in row)

    back = pio.load_model(path)
    for name in ("operators", "markers", "P_left", "P_right", "reference_q"):
        np.testing.assert_array_equal(getattr(back, name), getattr(m, name))
    assert back.residual_rms_px == m.residual_rms_px
    assert back.per_joint_rms_px == m.per_joint_rms_px
    assert back.n_outliers == 2 and back.outliers == m.outliers and back.n_observations == 432
    assert back.image_size == (640, 480) and back.warnings == m.warnings
    assert [r.rank_deficient for r in back.joints] == [False, False, True]
    assert np.isnan(back.joints[1].rms_free_px) and back.joints[0].rms_fixed_px == m.joints[0].rms_fixed_px


def test_model_minimal_fields_and_defaults(tmp_path):
    """A model holding only the fields interface.md requires loads with the dataclass defaults."""
    doc = pio.model_to_json(model_with_every_field())
    for key in ("outliers", "joints", "warnings", "image_size", "reference_q", "n_observations"):
        del doc[key]
    m = pio.model_from_json(doc, "m.json")
    assert m.outliers == [] and m.joints == [] and m.warnings == [] and m.reference_q is None
    assert m.image_size == (1024, 768) and m.n_observations == 0


def test_model_nan_statistics_are_null():
    m = model_with_every_field()
    m.residual_rms_px = float("nan")
    m.per_joint_rms_px = []
    doc = pio.model_to_json(m)
    assert doc["residual_rms_px"] is None and doc["per_joint_rms_px"] == [None] * 3
    json.dumps(doc, allow_nan=False)
    assert np.isnan(pio.model_from_json(doc).residual_rms_px)


@needs_recorded
def test_load_recorded_data(tmp_path):
    t = pio.load_trials(RECORDED)
    assert (t.n_samples, t.n_joints, t.n_markers) == (54, 6, 4)
    assert t.image_size == (1024, 768)
    assert np.bincount(t.joint).tolist() == [9] * 6
    assert t.visible().all()
    np.testing.assert_allclose(t.infer_reference_q(), t.reference_q)
    pio.save_trials(t, tmp_path / "copy.json")
    back = pio.load_trials(tmp_path / "copy.json")
    np.testing.assert_array_equal(back.left, t.left)
    np.testing.assert_array_equal(back.q, t.q)


# ------------------------------------------------------------------------------------------------
# Atomic writing


def test_invalid_model_never_overwrites(tmp_path):
    path = write(tmp_path, "sentinel", "m.json")
    m = model_with_every_field()
    m.markers[1] = 0.0
    with pytest.raises(ValueError, match=r"m\.json \(not written\): markers\[1\]: the zero vector"):
        pio.save_model(m, path)
    assert path.read_text() == "sentinel"
    assert os.listdir(tmp_path) == ["m.json"]


def test_interrupted_write_leaves_old_file(tmp_path, monkeypatch):
    path = write(tmp_path, "sentinel", "m.json")

    def interrupted(src, dst):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", interrupted)  # the os module io.output writes with
    with pytest.raises(KeyboardInterrupt):
        pio.save_model(model_with_every_field(), path)
    assert path.read_text() == "sentinel"
    assert os.listdir(tmp_path) == ["m.json"]  # temporary file removed


def test_write_errors_are_value_errors(tmp_path):
    with pytest.raises(ValueError, match=r"cannot write: directory .* does not exist"):
        pio.save_model(model_with_every_field(), tmp_path / "missing" / "m.json")
    with pytest.raises(ValueError, match=r"cannot write: is a directory"):
        pio.save_model(model_with_every_field(), tmp_path)


def test_written_file_mode_is_not_private(tmp_path):
    path = tmp_path / "m.json"
    pio.save_model(model_with_every_field(), path)
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask


# ------------------------------------------------------------------------------------------------
# Bad files: every message names the file and the place


def test_exact_message_example(tmp_path):
    doc = trials_doc(n_markers=4, per_joint=13)
    doc["samples"][12]["left"][3] = "abc"
    path = write(tmp_path, doc, "trials.json")
    with pytest.raises(ValueError) as e:
        pio.load_trials(str(path))
    assert str(e.value) == f'{path}: samples[12].left[3]: expected [u, v] or null, got "abc"'
    with pytest.raises(ValueError) as e:
        pio.trials_from_json(doc, "trials.json")
    assert str(e.value) == 'trials.json: samples[12].left[3]: expected [u, v] or null, got "abc"'


@pytest.mark.parametrize("content, message", [
    ("", "empty file"),
    ("   \n", "empty file"),
    ("{", "not a JSON trials file: Expecting property name enclosed in double quotes at line 1 column 2"),
    ("[1, 2,]", "not a JSON trials file"),
    ('{"a": 1, "a": 2}', 'duplicated key "a"'),
    ("1" * 5000, "not a valid JSON trials file"),  # beyond Python's integer digit limit
    ("[" * 100000 + "]" * 100000, "nested too deeply"),
])
def test_not_json(tmp_path, content, message):
    path = write(tmp_path, content, "trials.json")
    with pytest.raises(ValueError, match=r"^.*trials\.json: ") as e:
        pio.load_trials(path)
    assert message in str(e.value)


def test_not_utf8(tmp_path):
    path = tmp_path / "trials.json"
    path.write_bytes(b'{"format": "\xff"}')
    with pytest.raises(ValueError, match=r"trials\.json: not a JSON trials file: not UTF-8"):
        pio.load_trials(path)


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(ValueError, match=r"nope\.json: no such file \(expected a trials file\)"):
        pio.load_trials(tmp_path / "nope.json")
    with pytest.raises(ValueError, match=r"is a directory \(expected a model file\)"):
        pio.load_model(tmp_path)


def _set(doc: dict, path: tuple, value):
    d = doc
    for k in path[:-1]:
        d = d[k]
    if value is _DELETE:
        del d[path[-1]]
    else:
        d[path[-1]] = value
    return doc


_DELETE = object()
NaN = float("nan")

BAD_TRIALS = [
    # (path in the document, new value, expected message after "t.json: ")
    (("format",), _DELETE, 'format: missing (expected "projkin-trials/1")'),
    (("format",), "projkin-trials/2", 'format: expected "projkin-trials/1", got "projkin-trials/2"'),
    (("format",), "projkin-model/1", "(this is a model file)"),
    (("image_size",), _DELETE, "image_size: missing"),
    (("image_size",), [1024], "image_size: expected [width, height] in pixels, got a list of 1"),
    (("image_size", 0), 0, "image_size[0]: 0 out of range"),
    (("image_size", 1), 76.5, "image_size[1]: expected a positive integer, got 76.5"),
    (("n_markers",), True, "n_markers: expected a positive integer, got true"),
    (("n_markers",), 4, "samples[0].left: expected 4 markers (n_markers), got 3"),
    (("samples",), [], "samples: empty"),
    (("samples",), {"q": []}, "samples: expected a list of samples"),
    (("samples", 1), [1, 2], "samples[1]: expected a sample"),
    (("samples", 2, "q"), _DELETE, "samples[2].q: missing"),
    (("samples", 2, "q"), [0.1], "samples[2].q: expected 2 joint angles (as in samples[0].q), got 1"),
    (("samples", 0, "q"), [], "samples[0].q: empty"),
    (("samples", 2, "q", 1), "0.3", 'samples[2].q[1]: expected a number, got "0.3"'),
    (("samples", 2, "q", 1), False, "samples[2].q[1]: expected a number, got false"),
    (("samples", 2, "q", 1), NaN, "samples[2].q[1]: expected a finite number, got NaN"),
    (("samples", 2, "q", 1), 1e999, "samples[2].q[1]: expected a finite number, got Infinity"),
    (("samples", 2, "q", 1), 5e3, "samples[2].q[1]: implausible value 5000.0"),
    (("samples", 2, "q", 1), 10 ** 400, "samples[2].q[1]: expected a number, got a huge integer"),
    (("samples", 3, "joint"), 2, "samples[3].joint: 2 out of range, expected a joint index or null in [0, 1]"),
    (("samples", 3, "joint"), -1, "samples[3].joint: -1 out of range"),
    (("samples", 3, "joint"), 0.5, "samples[3].joint: expected a joint index or null, got 0.5"),
    (("samples", 3, "joint"), True, "samples[3].joint: expected a joint index or null, got true"),
    (("samples", 3, "joint"), _DELETE, "samples[3].joint: missing"),
    (("samples", 4, "right"), _DELETE, "samples[4].right: missing (expected marker images)"),
    (("samples", 4, "right"), "none", 'samples[4].right: expected a list of 3 markers ([u, v] or null), got "none"'),
    (("samples", 4, "right"), [None, None], "samples[4].right: expected 3 markers (n_markers), got 2"),
    (("samples", 4, "right", 1), [1.0, 2.0, 1.0], "samples[4].right[1]: expected [u, v] or null, got [1.0, 2.0, 1.0]"),
    (("samples", 4, "right", 1), [1.0, NaN], "samples[4].right[1][1]: expected a finite number, got NaN"),
    (("samples", 4, "right", 1), [1.0, None], "samples[4].right[1][1]: expected a number, got null"),
    (("samples", 4, "right", 1), [2e7, 1.0], "samples[4].right[1][0]: implausible value 20000000.0 (|x| > 1e+07)"),
    (("samples", 4, "left", 0), [True, 1.0], "samples[4].left[0][0]: expected a number, got true"),
    (("reference_q",), [0.1, 0.2, 0.3], "reference_q: expected 2 joint angles, got 3"),
    (("reference_q", 0), "x", 'reference_q[0]: expected a number, got "x"'),
]


@pytest.mark.parametrize("path, value, message", BAD_TRIALS, ids=[m[:40] for _, _, m in BAD_TRIALS])
def test_bad_trials(tmp_path, path, value, message):
    doc = _set(trials_doc(), path, value)
    file = write(tmp_path, json.dumps(doc), "t.json")
    with pytest.raises(ValueError) as e:
        pio.load_trials(file)
    text = str(e.value)
    assert text.startswith(f"{file}: "), text
    assert message in text, text


def test_trials_not_an_object():
    with pytest.raises(ValueError, match=r'^t\.json: expected a JSON object with "format": "projkin-trials/1", got \[1\]'):
        pio.trials_from_json([1], "t.json")


def test_reference_q_null_is_absent():
    t = pio.trials_from_json(_set(trials_doc(), ("reference_q",), None), "t")
    assert t.reference_q is None


def test_too_few_samples_per_joint():
    doc = trials_doc()
    del doc["samples"][4]  # joint index 1 (joint 2 in words) now has 2 samples
    with pytest.raises(ValueError, match=r"^t: samples: joint 2 has 2 usable trial samples, need at least 3$"):
        pio.trials_from_json(doc, "t")


def test_joint_samples_without_stereo_markers():
    doc = trials_doc()
    doc["samples"][0]["left"] = [None] * 3
    with pytest.raises(ValueError, match=r"joint 1 has 2 usable trial samples \(1 of its 3 have no marker seen in both "
                                         r"images\), need at least 3"):
        pio.trials_from_json(doc, "t")


def test_too_few_markers_with_data():
    doc = trials_doc()
    for s in doc["samples"]:
        s["right"][2] = None
    with pytest.raises(ValueError, match=r"only 2 of 3 markers are ever seen in both images \[0, 1\], need at least 3"):
        pio.trials_from_json(doc, "t")
    with pytest.raises(ValueError, match=r"only 2 of 2 markers"):
        pio.trials_from_json(trials_doc(n_markers=2), "t")


def test_all_markers_lost():
    doc = trials_doc()
    for s in doc["samples"]:
        s["left"] = [None] * 3
        s["right"] = [None] * 3
    with pytest.raises(ValueError, match=r"^t: samples: all markers lost"):
        pio.trials_from_json(doc, "t")


def test_integral_floats_are_integers():
    doc = trials_doc()
    doc["n_markers"] = 3.0
    doc["samples"][0]["joint"] = 0.0
    assert pio.trials_from_json(doc, "t").joint[0] == 0


def test_save_refuses_unloadable_trials(tmp_path):
    t = pio.trials_from_json(trials_doc(), "t")
    t.q[0, 0] = np.nan
    with pytest.raises(ValueError, match=r"t\.json \(not written\): samples\[0\]\.q\[0\]: expected a finite number"):
        pio.save_trials(t, tmp_path / "t.json")
    assert not (tmp_path / "t.json").exists()
    t.q = t.q[:, :1]
    with pytest.raises(ValueError, match=r"TrialData: inconsistent shapes"):
        pio.trials_to_json(TrialData((10, 10), t.q, t.joint[:3], t.left, t.right))


REQUIRED_MODEL = ["format", "n_joints", "n_markers", "operators", "markers", "P_left", "P_right",
                  "residual_rms_px", "per_joint_rms_px", "n_outliers"]


@pytest.mark.parametrize("key", REQUIRED_MODEL)
def test_model_missing_field(key):
    doc = pio.model_to_json(model_with_every_field())
    del doc[key]
    with pytest.raises(ValueError, match=rf"^m\.json: {key}: missing"):
        pio.model_from_json(doc, "m.json")


BAD_MODEL = [
    (("format",), "projkin-trials/1", 'format: expected "projkin-model/1", got "projkin-trials/1" (this is a trial'),
    (("n_joints",), 4, "operators: expected 4 operators (n_joints), got 3"),
    (("n_joints",), 0, "n_joints: 0 out of range"),
    (("n_markers",), "4", 'n_markers: expected a positive integer, got "4"'),
    (("n_markers",), 5, "markers: expected 5 markers (n_markers), got 4"),
    (("operators", 1), [[1, 0, 0, 0]] * 3, "operators[1]: expected a 4x4 matrix (list of 4 rows of 4 numbers), got a list of 3"),
    (("operators", 1, 2), [1, 0, 0], "operators[1][2]: expected a row of 4 numbers, got [1, 0, 0]"),
    (("operators", 2, 3, 3), NaN, "operators[2][3][3]: expected a finite number, got NaN"),
    (("operators", 2, 3, 3), True, "operators[2][3][3]: expected a number, got true"),
    (("markers", 2), [0, 0, 0, 0], "markers[2]: the zero vector is not a homogeneous point"),
    (("markers", 2), [1, 2, 3], "markers[2]: expected a homogeneous point [x, y, z, w], got a list of 3"),
    (("P_left",), [[1, 0, 0, 0], [0, 1, 0, 0], [1, 1, 0, 0]], "P_left: camera matrix of rank < 3"),
    (("P_right", 0, 0), None, "P_right[0][0]: expected a number, got null"),
    (("residual_rms_px",), -1.0, "residual_rms_px: expected a number >= 0, got -1.0"),
    (("residual_rms_px",), "0.1", 'residual_rms_px: expected a number, got "0.1"'),
    (("per_joint_rms_px",), [0.1], "per_joint_rms_px: expected 3 values (n_joints), got 1"),
    (("n_outliers",), -2, "n_outliers: -2 out of range"),
    (("outliers", 0), [1, 2], "outliers[0]: expected [sample, marker, camera], got [1, 2]"),
    (("outliers", 1, 2), 2, "outliers[1][2]: 2 out of range, expected a camera index (0 left, 1 right) in [0, 1]"),
    (("outliers", 1, 1), 4, "outliers[1][1]: 4 out of range, expected a marker index in [0, 3]"),
    (("joints", 0, "rank_deficient"), 1, "joints[0].rank_deficient: expected true or false, got 1"),
    (("joints", 0, "joint"), 3, "joints[0].joint: 3 out of range"),
    (("warnings", 1), 3, "warnings[1]: expected a string, got 3"),
    (("reference_q",), [0, 0], "reference_q: expected 3 joint angles, got 2"),
    (("image_size",), [640, -480], "image_size[1]: -480 out of range"),
    (("n_observations",), 1.5, "n_observations: expected a count, got 1.5"),
]


@pytest.mark.parametrize("path, value, message", BAD_MODEL, ids=[m[:40] for _, _, m in BAD_MODEL])
def test_bad_model(tmp_path, path, value, message):
    doc = _set(copy.deepcopy(pio.model_to_json(model_with_every_field())), path, value)
    file = write(tmp_path, doc, "m.json")
    with pytest.raises(ValueError) as e:
        pio.load_model(file)
    text = str(e.value)
    assert text.startswith(f"{file}: "), text
    assert message in text, text


def test_model_not_an_object():
    with pytest.raises(ValueError, match=r'^model: expected a JSON object with "format": "projkin-model/1", got "x"'):
        pio.model_from_json("x")


def test_parse_points_and_joints_for_other_files():
    pts = pio.parse_points([[1, 2], None, [3.5, 4]], "target.json: left", 3)
    assert pts.shape == (3, 2) and np.isnan(pts[1]).all() and pts[2].tolist() == [3.5, 4.0]
    with pytest.raises(ValueError, match=r'^line 3: left\[0\]: expected \[u, v\] or null, got "a"$'):
        pio.parse_points(["a", None, None], "line 3: left", 3)
    with pytest.raises(ValueError, match=r"^q: expected 2 joint angles, got 3$"):
        pio.parse_joints([1, 2, 3], "q", 2)
