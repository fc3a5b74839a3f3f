"""Human-readable output of the metric self-calibration: `projkin metric --table` and
`projkin report` (markdown). Joints are numbered 1..n here, as a person reads them; the JSON
outputs keep 0-based indices.
"""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np

from projkin.metric.geometry import MetricResult
from projkin.metric.linalg import rotation_angle_deg
from projkin.model import ProjectiveModel
from projkin.trials import TrialData

# Joint references in the warnings of the model and of the metric result (0-based, as in their
# JSON): "joint 2", "joints [0, 3]", "axes 1 and 2".
_JOINT_REF = re.compile(r"\b(joints? |axes )(\[?)(\d+(?:(?:, | and )\d+)*)")


def one_based(text: str) -> str:
    """A warning's joint and axis references renumbered 1..n, as the tables number them."""

    def renumber(m: re.Match) -> str:
        return m.group(1) + m.group(2) + re.sub(r"\d+", lambda d: str(int(d.group()) + 1), m.group(3))

    return _JOINT_REF.sub(renumber, " ".join(str(text).split()))


def _truth_arrays(truth: Any) -> dict:
    """The usable parts of a ground-truth block (`truth_summary` layout), as arrays; {} if none."""
    if not isinstance(truth, dict):
        return {}
    out = {}
    for key, shape in (
        ("axis_angles_deg", None),
        ("link_lengths", None),
        ("K_left", (3, 3)),
        ("K_right", (3, 3)),
        ("T_world_left", (4, 4)),
        ("T_world_right", (4, 4)),
    ):
        try:
            a = np.asarray(truth[key], dtype=float)
        except (KeyError, TypeError, ValueError):
            continue
        if (shape is None and a.ndim == 1) or a.shape == shape:
            out[key] = a
    return out


def _fmt(v: float, digits: int = 3) -> str:
    return f"{v:.{digits}f}" if v is not None and math.isfinite(v) else "-"


def _axis_rows(result: MetricResult, truth: dict) -> list[list[str]]:
    n = len(result.axis_angles_deg)
    ta, tl = truth.get("axis_angles_deg"), truth.get("link_lengths")
    ta = ta if ta is not None and ta.shape == (n,) else None
    tl = tl if tl is not None and tl.shape == (n,) else None
    rows = []
    for i in range(n):
        a, ll = float(result.axis_angles_deg[i]), float(result.link_lengths[i])
        d, al, th = result.dh[i, 0], np.degrees(result.dh[i, 2]), np.degrees(result.dh[i, 3])
        row = [f"{i + 1}-{i + 2}", _fmt(a, 3)]  # joints numbered 1..n
        if ta is not None:
            row += [_fmt(float(ta[i]), 3), _fmt(a - float(ta[i]), 3)]
        row.append(_fmt(ll, 4))
        if tl is not None:
            row += [_fmt(float(tl[i]), 4), _fmt(ll - float(tl[i]), 4)]
        row += [_fmt(float(d), 4), _fmt(float(al), 2), _fmt(float(th), 2)]
        rows.append(row)
    return rows


def _axis_header(truth: dict, n: int) -> list[str]:
    head = ["axes", "angle [deg]"]
    if "axis_angles_deg" in truth and truth["axis_angles_deg"].shape == (n,):
        head += ["true [deg]", "error [deg]"]
    head.append("link length")
    if "link_lengths" in truth and truth["link_lengths"].shape == (n,):
        head += ["true", "error"]
    head += ["DH d", "DH alpha [deg]", "DH theta [deg]"]
    return head


def _k_rows(result: MetricResult, truth: dict) -> list[list[str]]:
    rows = []
    for cam, K in (("left", result.K_left), ("right", result.K_right)):
        vals = [K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]]
        rows.append([cam] + [_fmt(float(v), 2) for v in vals])
        Kt = truth.get(f"K_{cam}")
        if Kt is not None:
            tv = [Kt[0, 0], Kt[1, 1], Kt[0, 2], Kt[1, 2], Kt[0, 1]]
            rows.append([f"{cam} (true)"] + [_fmt(float(v), 2) for v in tv])
            rows.append(
                [f"{cam} (error)", f"{100 * (vals[0] / tv[0] - 1):+.2f} %", f"{100 * (vals[1] / tv[1] - 1):+.2f} %"]
                + [_fmt(float(a - b), 2) for a, b in zip(vals[2:], tv[2:], strict=True)]
            )
    return rows


def _text_table(head: list[str], rows: list[list[str]]) -> list[str]:
    widths = [max(len(h), *(len(r[k]) for r in rows)) for k, h in enumerate(head)]
    out = ["  ".join(h.rjust(wd) for h, wd in zip(head, widths, strict=True))]
    out += ["  ".join(c.rjust(wd) for c, wd in zip(r, widths, strict=True)) for r in rows]
    return out


def _md_table(head: list[str], rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(head) + " |", "|" + "|".join("---:" for _ in head) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def format_table(result: MetricResult, truth: dict | None = None) -> str:
    """Human-readable tables of a `MetricResult` (axes, DH, intrinsics, cameras, warnings);
    joints numbered 1..n.

    Args:
        truth: optional ground truth in the `truth_summary` layout, shown beside.
    """
    t = _truth_arrays(truth)
    n = len(result.axis_angles_deg)
    lines = [
        f"metric self-calibration: {result.n_joints} joints"
        + (
            f", bundle adjustment on {result.n_points} image points ({result.data}), RMS {result.rms_px:.3f} px"
            if result.refined
            else ", linear upgrade only"
        )
    ]
    lines += _text_table(_axis_header(t, n), _axis_rows(result, t))
    lines.append("lengths in units of the largest common-normal distance")
    lines.append("")
    lines += _text_table(["camera", "fx", "fy", "cx", "cy", "skew"], _k_rows(result, t))
    lines.append("")
    for cam, T in (("left", result.T_world_left), ("right", result.T_world_right)):
        lines.append(f"{cam} camera centre in the base frame: " + ", ".join(f"{v:.4f}" for v in T[:3, 3]))
    lines.append(f"baseline: {np.linalg.norm(result.T_world_left[:3, 3] - result.T_world_right[:3, 3]):.4f}")
    if result.warnings:
        lines.append(f"warnings ({len(result.warnings)}):")
        lines += [f"  - {one_based(w)}" for w in result.warnings]
    else:
        lines.append("warnings: none")
    return "\n".join(lines)


def report_markdown(
    model: ProjectiveModel,
    result: MetricResult | None,
    *,
    trials: TrialData | None = None,
    truth: dict | None = None,
    source: str = "",
    metric_error: str | None = None,
    std: tuple[dict | None, str | None] | None = None,
) -> str:
    """Markdown report like the paper's Table 1, with the metric self-calibration.

    Per-joint residuals with fixed and with free markers (from ``model.joints``), axis angles,
    link lengths and DH parameters of consecutive axes, the intrinsics — and the true values
    beside them when ``truth`` (the `truth_summary` layout, e.g. ``trials.meta["truth"]`` of
    simulated data) is given. Joints are numbered 1..n, in the tables and in the warnings (the
    model and metric JSON number them from 0).

    Args:
        model: the fitted projective model.
        result: its `MetricResult`, or None when self-calibration failed (``metric_error`` says why).
        trials: the trial data (for the data summary).
        source: the trial file's name, for the title.
        std: (standard deviations, why not) of `projkin.metric.std.safe_metric_std`, shown
            after the intrinsics; None: not shown.
    """
    t = _truth_arrays(truth)
    lines = [f"# projkin calibration report{': ' + source if source else ''}", ""]
    if trials is not None:
        lines.append(
            f"Data: {trials.n_samples} samples, {trials.n_joints} joints, {trials.n_markers} "
            f"markers, images {trials.image_size[0]}×{trials.image_size[1]} px."
        )
        meta = trials.meta or {}
        if meta.get("source") == "projkin.sim":
            lines.append(
                f"Simulated: robot `{meta.get('robot', '?')}`, image noise σ = "
                f"{meta.get('sigma', '?')} px per coordinate"
                + (" — true values from the simulator beside the recovered ones." if t else ".")
            )
    obs = f" over {model.n_observations} observations" if model.n_observations else ""
    lines += [f"Projective model: overall RMS {_fmt(model.residual_rms_px)} px{obs}, {model.n_outliers} outliers.", ""]

    lines += [
        "## Residuals per joint (Table 1)",
        "",
        "Joints are numbered 1..n here and below (the model and metric JSON files count from 0).",
        "",
    ]
    reports = {r.joint: r for r in model.joints}
    rows = []
    for j in range(model.n_joints):
        r = reports.get(j)
        free = (
            r.rms_free_px
            if r is not None
            else (model.per_joint_rms_px[j] if j < len(model.per_joint_rms_px) else float("nan"))
        )
        rows.append(
            [
                str(j + 1),
                str(r.n_positions) if r is not None else "-",
                _fmt(r.rms_fixed_px if r is not None else float("nan")),
                _fmt(free),
                "yes" if r is not None and r.rank_deficient else "",
            ]
        )
    lines += _md_table(
        ["joint", "positions", "RMS fixed markers [px]", "RMS free markers [px]", "rank deficient"], rows
    )
    lines.append("")
    lines.append(
        "Fixed: each joint alone with its markers fixed where its triangulations put them at the reference "
        "(eq 26); free: the final model with the markers free too (eq 28)."
    )
    lines.append("")

    lines += ["## Metric self-calibration", ""]
    if result is None:
        lines += [f"Failed: {metric_error or 'unknown error'}", ""]
    else:
        how = (
            f"bundle adjustment on {result.n_points} image points ({result.data}), RMS {result.rms_px:.3f} px"
            if result.refined
            else "linear upgrade only"
        )
        lines += [
            f"Upgrade: plane at infinity and absolute conic from the operators, then {how}.",
            "Angles between consecutive axes (as lines, 0–90°); link lengths are common-normal "
            "distances in units of the largest; DH rows per pair of axes (d in the same unit).",
            "",
        ]
        n = len(result.axis_angles_deg)
        lines += _md_table(_axis_header(t, n), _axis_rows(result, t))
        lines += ["", "### Intrinsics", ""]
        lines += _md_table(["camera", "fx", "fy", "cx", "cy", "skew"], _k_rows(result, t))
        lines.append("")
        if std is not None:
            lines += metric_std_markdown(std[0], [r[0] for r in _axis_rows(result, t)], std[1])
        if "T_world_left" in t and "T_world_right" in t:
            lines += ["### Camera poses (base frame, unit = largest link length)", ""]
            rows = []
            for cam in ("left", "right"):
                T = getattr(result, f"T_world_{cam}")
                Tt = t[f"T_world_{cam}"]
                rows.append(
                    [
                        cam,
                        ", ".join(f"{v:.4f}" for v in T[:3, 3]),
                        ", ".join(f"{v:.4f}" for v in Tt[:3, 3]),
                        _fmt(float(np.linalg.norm(T[:3, 3] - Tt[:3, 3])), 4),
                        _fmt(rotation_angle_deg(T[:3, :3].T @ Tt[:3, :3]), 3),
                    ]
                )
            lines += _md_table(["camera", "centre", "true centre", "error", "rotation error [deg]"], rows)
            lines.append("")
    warn = list(model.warnings) + (list(result.warnings) if result is not None else [])
    lines += ["## Warnings", ""]
    lines += [f"- {one_based(w)}" for w in warn] if warn else ["none"]
    return "\n".join(lines) + "\n"


def metric_std_markdown(std: dict | None, axis_labels: list[str] | None = None, error: str | None = None) -> list[str]:
    """Markdown lines of a report: the standard deviations `metric_std` computed.

    Args:
        std: `metric_std`'s dict (arrays or lists), or None when it could not be computed.
        axis_labels: one label per pair of consecutive axes, as the report's axis table names
            them (default "1-2", "2-3", ...).
        error: why ``std`` is None.
    """
    lines = ["### Standard deviations (from the fit's covariance)", ""]
    if std is None:
        return lines + [f"Not available: {error or 'the model has no uncertainty block'}", ""]
    a = np.ravel(np.asarray(std["axis_angles_deg"], dtype=float))
    ll = np.ravel(np.asarray(std["link_lengths"], dtype=float))
    labels = (
        axis_labels
        if axis_labels is not None and len(axis_labels) == a.size
        else [f"{i + 1}-{i + 2}" for i in range(a.size)]
    )
    lines += [
        f"Monte Carlo over {int(std['n_samples'])} models drawn from the fit's covariance "
        "(docs/method.md §11), each upgraded linearly (`projkin metric --std`); link lengths are "
        "in units of the largest (its own std is therefore about 0).",
        "",
        "| axes | angle std [deg] | link length std |",
        "|---|---|---|",
    ]
    lines += [f"| {lab} | {x:.3g} | {y:.3g} |" for lab, x, y in zip(labels, a, ll, strict=True)]
    lines += ["", "| camera | fx std | fy std | cx std | cy std | skew std |", "|---|---|---|---|---|---|"]
    for cam in ("left", "right"):
        K = np.asarray(std[f"K_{cam}"], dtype=float)
        lines.append(
            f"| {cam} | " + " | ".join(f"{v:.3g}" for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1])) + " |"
        )
    return lines + [""]
