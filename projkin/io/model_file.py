"""Model files (``projkin-model/1``, docs/interface.md): read, checked and written, with the
fit's report, the lens model and the uncertainty block."""

from __future__ import annotations

import os
from dataclasses import asdict, is_dataclass
from typing import Any

import numpy as np

from projkin.io.camera_names import parse_camera_names
from projkin.io.caps import CLI_CAPS
from projkin.io.checks import (
    Where,
    as_list,
    as_object,
    check_format,
    integer,
    matrix,
    number,
    number_or_null,
    parse_image_size,
    parse_joint_types,
    parse_joints,
    require,
    show,
    vector,
)
from projkin.io.jsonfile import dumps, load_json, plain
from projkin.io.output import write_atomic
from projkin.io.trials_file import parse_distortion
from projkin.model import FORMAT_MODEL, JointReport, ProjectiveModel


def model_to_json(m: ProjectiveModel) -> dict:
    """The ``projkin-model/1`` document of ``m``: the fields of docs/interface.md, then the reports."""
    n, M = m.n_joints, m.n_markers
    per_joint = list(m.per_joint_rms_px) if len(m.per_joint_rms_px) else [None] * n
    # The geometry keeps NaN (so saving names it as an error); statistics turn NaN into null.
    geometry = {name: np.asarray(getattr(m, name), dtype=float).tolist() for name in ("operators", "markers")}
    geometry |= {f"P_{name}": np.asarray(m.camera(name), dtype=float).tolist() for name in m.camera_names}
    return (
        {"format": FORMAT_MODEL, "n_joints": n, "n_markers": M, "cameras": list(m.camera_names), **geometry}
        | plain(
            {
                "residual_rms_px": m.residual_rms_px,
                "per_joint_rms_px": per_joint,
                "n_outliers": int(m.n_outliers),
                "n_observations": int(m.n_observations),
                "image_size": [int(m.image_size[0]), int(m.image_size[1])],
                "reference_q": None if m.reference_q is None else np.asarray(m.reference_q, dtype=float),
                "outliers": [[int(v) for v in o] for o in m.outliers],
                "joints": [asdict(r) if is_dataclass(r) else dict(r) for r in m.joints],
                "warnings": [str(s) for s in m.warnings],
                "joint_types": [str(v) for v in m.joint_types],
                "distortion": m.distortion,
            }
        )
        | ({} if m.uncertainty is None else {"uncertainty": _uncertainty_to_json(m.uncertainty)})
    )


def _uncertainty_to_json(u: Any) -> dict:
    """The fit's covariance block (optional field ``uncertainty``, see projkin.estimation.uncertainty)."""
    out = {
        "parameters": "chart coordinates per operator at reference_q (10 revolute, 6 prismatic), "
        "3 per marker, 7 of the right camera"
        + (
            ""
            if u.lens is None
            else ", then the lens: "
            + ("the centres (left u, v, right u, v) and " if u.free_lens_centre else "")
            + "lambda (left, right)"
        ),
        "joint_types": [str(t) for t in u.joint_types],
        "sigma_px": float(u.sigma_px),
        "n_residuals": int(u.n_residuals),
        "effective_parameters": float(u.effective_parameters),
        "gauge_dims": int(u.gauge_dims),
    }
    for name in ("reference_q", "operators", "markers", "cameras", "camera_basis", "covariance", "prior_information"):
        a = getattr(u, name)
        out[name] = None if a is None else np.asarray(a, dtype=float).tolist()
    out["operator_basis"] = [np.asarray(b, dtype=float).tolist() for b in u.operator_basis]  # dof_i × 4 × 4
    if u.lens is not None:  # optional: without it the covariance is the pinhole cameras'
        out["lens"] = {
            "lambda": [float(v) for v in u.lens],
            "centre": np.asarray(u.lens_centre, float).tolist(),
            "scale": float(u.lens_scale),
            "centre_free": bool(u.free_lens_centre),
        }
    return out


def _uncertainty_lens(x: Any, where: Where) -> dict:
    """The optional ``lens`` of an uncertainty block: the linearisation point of its lens
    parameters (ModelUncertainty's lens fields; {} when absent: pinhole cameras)."""
    if x is None:
        return {}
    x = as_object(x, where, "a lens object (lambda, centre, scale, centre_free)")
    free = x.get("centre_free", False)
    if not isinstance(free, bool):
        raise where.key("centre_free").error(f"expected true or false, got {show(free)}")
    try:
        lam = np.asarray(require(x, "lambda", where, "[left, right]"), dtype=float)
        centre = np.asarray(require(x, "centre", where, "[[u, v], [u, v]]"), dtype=float)
    except (TypeError, ValueError, OverflowError):  # OverflowError: an integer beyond any float
        raise where.error("lambda and centre: expected lists of numbers") from None
    return {
        "lens": lam,
        "lens_centre": centre,
        "free_lens_centre": free,
        "lens_scale": number(require(x, "scale", where, "R in pixels"), where.key("scale")),
    }


def _uncertainty(x: Any, where: Where) -> Any:
    """Parse the optional ``uncertainty`` block of a model (shapes checked together)."""
    from projkin.estimation.uncertainty import ModelUncertainty

    x = as_object(x, where, "an uncertainty object")
    arrays: dict[str, Any] = {}
    for name in (
        "reference_q",
        "operators",
        "markers",
        "cameras",
        "operator_basis",
        "camera_basis",
        "covariance",
        "prior_information",
    ):
        v = x.get(name)
        if v is None and name == "camera_basis":
            arrays[name] = None
            continue
        if name == "operator_basis":  # one (dof_i, 4, 4) basis per joint: sizes differ by kind
            v = require(x, name, where, "a list of chart bases")
            if not isinstance(v, list):
                raise where.key(name).error("expected a list of chart bases (one per joint)")
            try:
                arrays[name] = [np.asarray(b, dtype=float) for b in v]
            except (TypeError, ValueError, OverflowError):  # OverflowError: an integer beyond any float
                raise where.key(name).error("expected a (nested) list of numbers") from None
            continue
        try:
            arrays[name] = np.asarray(require(x, name, where, "an array of numbers"), dtype=float)
        except (TypeError, ValueError, OverflowError):  # OverflowError: an integer beyond any float
            raise where.key(name).error("expected a (nested) list of numbers") from None
    u = ModelUncertainty(
        **arrays,
        sigma_px=number(require(x, "sigma_px", where, "σ̂ in pixels"), where.key("sigma_px")),
        n_residuals=integer(x.get("n_residuals", 0), where.key("n_residuals"), 0, None, "a count"),
        effective_parameters=number(x.get("effective_parameters", 0.0), where.key("effective_parameters")),
        gauge_dims=integer(x.get("gauge_dims", 0), where.key("gauge_dims"), 0, None, "a count"),
        joint_types=None
        if x.get("joint_types") is None
        else parse_joint_types(x["joint_types"], where.key("joint_types"), len(arrays["operators"])),
        **_uncertainty_lens(x.get("lens"), where.key("lens")),
    )
    try:
        u.check()
    except (ValueError, IndexError) as e:
        raise where.error(str(e).removeprefix("uncertainty.")) from None
    return u


#: An operator entry beyond this overflows the products of n operators and a marker (|x| ≤ 1.8e308).
MAX_OPERATOR_ENTRY = 1e100


def _check_operators(operators: np.ndarray, where: Where) -> None:
    """Refuse operators (n, 4, 4) no prediction can use: all zeros (it maps every point to
    nothing), or entries so large that products of them overflow to inf (every image NaN)."""
    for i, H in enumerate(operators):
        if not np.abs(H).any():
            raise where.index(i).error("an all-zero operator maps every point to nothing")
        peak = float(np.abs(H).max())
        if peak > MAX_OPERATOR_ENTRY:
            raise where.index(i).error(
                f"entry of size {peak:.3g} (more than {MAX_OPERATOR_ENTRY:g}: the model's predictions overflow)"
            )
    chain = np.eye(4)
    with np.errstate(over="ignore", invalid="ignore"):
        for i, H in enumerate(operators):  # the kinematic chain at q = 0: every prediction multiplies it
            chain = chain @ H
            if not np.isfinite(chain).all():
                raise where.index(i).error("the product of the operators up to this one overflows (entries too large)")


def _camera(x: Any, where: Where) -> np.ndarray:
    P = matrix(x, where, 3, 4)
    if np.linalg.matrix_rank(P) < 3:
        raise where.error("camera matrix of rank < 3")
    return P


def _joint_report(x: Any, where: Where, n_joints: int) -> JointReport:
    x = as_object(x, where, "a joint report object")
    rd = x.get("rank_deficient", False)
    if not isinstance(rd, bool):
        raise where.key("rank_deficient").error(f"expected true or false, got {show(rd)}")
    return JointReport(
        joint=integer(
            require(x, "joint", where, "a joint index"), where.key("joint"), 0, n_joints - 1, "a joint index"
        ),
        n_positions=integer(x.get("n_positions", 0), where.key("n_positions"), 0, None, "a count"),
        rms_fixed_px=number_or_null(x.get("rms_fixed_px"), where.key("rms_fixed_px"), nonnegative=True),
        rms_free_px=number_or_null(x.get("rms_free_px"), where.key("rms_free_px"), nonnegative=True),
        rank_deficient=rd,
    )


def model_from_json(obj: Any, where: str | os.PathLike | None = "model") -> ProjectiveModel:
    """Validate a decoded ``projkin-model/1`` document and build a ``ProjectiveModel``.

    Required: the fields of docs/interface.md. Optional (defaults of ``ProjectiveModel``):
    ``outliers, joints, warnings, image_size, reference_q, n_observations, uncertainty``.
    """
    w = Where(where)
    obj = check_format(obj, w, FORMAT_MODEL)
    n = integer(require(obj, "n_joints", w, "the number of joints"), w.key("n_joints"), 1, None, "a positive integer")
    M = integer(
        require(obj, "n_markers", w, "the number of markers"), w.key("n_markers"), 1, None, "a positive integer"
    )
    CLI_CAPS.check(w.key("n_joints"), "joints", n)
    CLI_CAPS.check(w.key("n_markers"), "markers", M)

    wo = w.key("operators")
    ops = as_list(require(obj, "operators", w, f"{n} 4x4 operators"), wo, f"a list of {n} 4x4 operators")
    if len(ops) != n:
        raise wo.error(f"expected {n} operators (n_joints), got {len(ops)}")
    operators = np.stack([matrix(H, wo.index(i), 4, 4) for i, H in enumerate(ops)])
    _check_operators(operators, wo)

    wm = w.key("markers")
    mk = as_list(require(obj, "markers", w, f"{M} homogeneous 4-vectors"), wm, f"a list of {M} 4-vectors")
    if len(mk) != M:
        raise wm.error(f"expected {M} markers (n_markers), got {len(mk)}")
    markers = np.stack([vector(X, wm.index(i), 4, "a homogeneous point [x, y, z, w]") for i, X in enumerate(mk)])
    zero = np.flatnonzero(~np.abs(markers).any(axis=1))
    if zero.size:
        raise wm.index(int(zero[0])).error("the zero vector is not a homogeneous point")

    names = parse_camera_names(obj.get("cameras"), w.key("cameras"))
    P = {f"P_{c}": _camera(require(obj, f"P_{c}", w, "a 3x4 camera matrix"), w.key(f"P_{c}")) for c in names}

    rms = number_or_null(
        require(obj, "residual_rms_px", w, "the residual RMS in pixels"), w.key("residual_rms_px"), nonnegative=True
    )
    wp = w.key("per_joint_rms_px")
    pj = as_list(require(obj, "per_joint_rms_px", w, f"{n} RMS values"), wp, f"a list of {n} RMS values")
    if len(pj) != n:
        raise wp.error(f"expected {n} values (n_joints), got {len(pj)}")
    per_joint = [number_or_null(v, wp.index(i), nonnegative=True) for i, v in enumerate(pj)]
    n_outliers = integer(
        require(obj, "n_outliers", w, "the number of outliers"), w.key("n_outliers"), 0, None, "a count"
    )

    kwargs: dict[str, Any] = {}
    if obj.get("image_size") is not None:
        kwargs["image_size"] = parse_image_size(obj["image_size"], w.key("image_size"))
    if obj.get("reference_q") is not None:
        kwargs["reference_q"] = parse_joints(obj["reference_q"], w.key("reference_q"), n)
    # Optional on reading: model files written before these fields existed still load.
    kwargs["joint_types"] = parse_joint_types(obj.get("joint_types"), w.key("joint_types"), n)
    kwargs["distortion"] = parse_distortion(
        obj.get("distortion"), w.key("distortion"), kwargs.get("image_size", (1024, 768)), names
    )
    if obj.get("n_observations") is not None:
        kwargs["n_observations"] = integer(obj["n_observations"], w.key("n_observations"), 0, None, "a count")
    outliers = []
    wl = w.key("outliers")
    for i, o in enumerate(as_list(obj.get("outliers", []), wl, "a list of [sample, marker, camera]")):
        if not isinstance(o, list) or len(o) != 3:
            raise wl.index(i).error(f"expected [sample, marker, camera], got {show(o)}")
        outliers.append(
            [
                integer(o[0], wl.index(i).index(0), 0, None, "a sample index"),
                integer(o[1], wl.index(i).index(1), 0, M - 1, "a marker index"),
                integer(
                    o[2],
                    wl.index(i).index(2),
                    0,
                    len(names) - 1,
                    "a camera index (0 left, 1 right)" if len(names) == 2 else "a camera index (in cameras)",
                ),
            ]
        )
    wj = w.key("joints")
    joints = [
        _joint_report(r, wj.index(i), n)
        for i, r in enumerate(as_list(obj.get("joints", []), wj, "a list of joint reports"))
    ]
    ww = w.key("warnings")
    warnings = as_list(obj.get("warnings", []), ww, "a list of strings")
    for i, s in enumerate(warnings):
        if not isinstance(s, str):
            raise ww.index(i).error(f"expected a string, got {show(s)}")

    if obj.get("uncertainty") is not None:
        kwargs["uncertainty"] = _uncertainty(obj["uncertainty"], w.key("uncertainty"))
        if kwargs["uncertainty"].n_joints != n or kwargs["uncertainty"].n_markers != M:
            raise w.key("uncertainty").error(f"is for another model (not {n} joints, {M} markers)")
    return ProjectiveModel(
        operators=operators,
        markers=markers,
        P_left=P[f"P_{names[0]}"],
        P_right=P[f"P_{names[1]}"],
        camera_names=names,
        more_cameras={c: P[f"P_{c}"] for c in names[2:]},
        residual_rms_px=rms,
        per_joint_rms_px=per_joint,
        n_outliers=n_outliers,
        outliers=outliers,
        joints=joints,
        warnings=list(warnings),
        **kwargs,
    )


def load_model(path: str | os.PathLike) -> ProjectiveModel:
    """Load and validate a ``projkin-model/1`` file."""
    return model_from_json(load_json(path, "model"), str(path))


def save_model(m: ProjectiveModel, path: str | os.PathLike) -> None:
    """Write ``m`` as ``projkin-model/1`` atomically; refuses a model that would not load back."""
    obj = model_to_json(m)
    model_from_json(obj, f"{path} (not written)")
    write_atomic(path, dumps(obj))
