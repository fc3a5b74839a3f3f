"""Metric self-calibration: the Euclidean robot and both cameras from a projective model (docs/method.md §6).

Where the steps live:

- ``upgrade``: the linear upgrade: the plane at infinity, the dual absolute conic, the upgrade H,
  twists and the cameras' decomposition (§6, steps 1–3).
- ``geometry``: the chain of axis lines, DH parameters, the base frame and ``MetricResult``.
- ``bundle``: the metric bundle adjustment and its starts (§6, step 4).
- ``self_calibration``: ``self_calibrate``, which runs them.
- ``report``: tables and the markdown report (the intrinsics and poses against eq 26, 28's fit).
- ``std``: Monte Carlo standard deviations of the metric quantities over the projective model's
  uncertainty (§11); not imported here (it needs ``projkin.estimation``).
- ``linalg``: small linear-algebra helpers shared by these modules.

The public names of the former ``projkin/metric.py`` are re-exported here.
"""

from projkin.metric.geometry import (
    ChainGeometry,
    MetricResult,
    align_similarity,
    base_frame,
    chain_geometry,
    count_directions,
    place_slides,
    truth_summary,
)
from projkin.metric.report import format_table, report_markdown
from projkin.metric.self_calibration import self_calibrate
from projkin.metric.upgrade import absolute_conic, decompose_camera, plane_at_infinity, twist_axes, upgrade_from

__all__ = [
    "ChainGeometry",
    "MetricResult",
    "absolute_conic",
    "align_similarity",
    "base_frame",
    "chain_geometry",
    "count_directions",
    "decompose_camera",
    "format_table",
    "place_slides",
    "plane_at_infinity",
    "report_markdown",
    "self_calibrate",
    "truth_summary",
    "twist_axes",
    "upgrade_from",
]
