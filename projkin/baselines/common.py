"""Pieces shared by the baseline servos: gain schedule, input checks (the speed cap and joint limits
are `projkin.control.safety.safe_command`, shared with projkin's own servo)."""

from __future__ import annotations

import numpy as np

GAIN_MODES = ("adaptive", "constant")


def stop_or_converged(n_visible: tuple[int, int], rms: float, n_joints: int, min_markers: int, tol_px: float):
    """The zero command of a safe stop (too few usable markers) or of convergence, else None."""
    from projkin.control.config import ServoCommand  # the shared command type

    zero = np.zeros(n_joints)
    if min(n_visible) < min_markers:
        return ServoCommand(
            zero,
            rms,
            False,
            n_visible=n_visible,
            reason=f"markers lost: {n_visible[0]} left, {n_visible[1]} right usable",
        )
    if rms < tol_px:
        return ServoCommand(zero, rms, True, reason="converged", n_visible=n_visible)
    return None


def adaptive_gain(x: float, lam_0: float, lam_inf: float, lam_slope: float) -> float:
    """ViSP's adaptive gain λ(x) = (λ₀ - λ∞) exp(-λ'₀ x / (λ₀ - λ∞)) + λ∞ (vpAdaptiveGain)."""
    span = lam_0 - lam_inf
    if span <= 0:
        return float(lam_inf)
    return float(span * np.exp(-lam_slope * x / span) + lam_inf)


def check_gains(cfg) -> None:
    """Validate the gain, period, speed and tolerance fields of a baseline config."""
    if cfg.gain not in GAIN_MODES:
        raise ValueError(f"gain: expected one of {GAIN_MODES}, got {cfg.gain!r}")
    for name in ("lam", "lam_0", "lam_inf", "dt", "max_qdot", "tol_px"):
        v = getattr(cfg, name)
        if not (isinstance(v, (int, float, np.number)) and np.isfinite(v) and v > 0):
            raise ValueError(f"{name}: must be a positive number, got {v!r}")
    if not (np.isfinite(cfg.lam_slope) and cfg.lam_slope >= 0) or cfg.lam_0 < cfg.lam_inf:
        raise ValueError("adaptive gain needs lam_0 ≥ lam_inf and lam_slope ≥ 0")
    if int(cfg.min_markers) != cfg.min_markers or cfg.min_markers < 1:
        raise ValueError(f"min_markers: must be a positive integer, got {cfg.min_markers!r}")


def check_targets(target_left, target_right) -> tuple[np.ndarray, np.ndarray]:
    """(M, 2) float targets, NaN allowed for markers without one; ValueError otherwise."""
    out = []
    for name, t in (("target_left", target_left), ("target_right", target_right)):
        t = np.asarray(t, dtype=float)
        if t.ndim != 2 or t.shape[1] != 2 or t.shape[0] < 1:
            raise ValueError(f"{name}: expected shape (M, 2), got {t.shape}")
        if np.isinf(t).any():
            raise ValueError(f"{name}: contains inf")
        out.append(t)
    if out[0].shape != out[1].shape:
        raise ValueError(f"target_left and target_right differ in shape: {out[0].shape} vs {out[1].shape}")
    if not (np.isfinite(out[0]).all(-1) | np.isfinite(out[1]).all(-1)).any():
        raise ValueError("targets: no marker has a target in either image")
    return out[0], out[1]


def check_measurement(q, left, right, n: int, M: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Joint reading (n,) and images (M, 2) as float arrays, or ValueError naming the culprit."""
    q = np.asarray(q, dtype=float)
    if q.shape != (n,) or not np.isfinite(q).all():
        raise ValueError(f"q: expected {n} finite joint readings, got shape {q.shape}")
    out = [q]
    for name, x in (("left", left), ("right", right)):
        x = np.asarray(x, dtype=float)
        if x.shape != (M, 2):
            raise ValueError(f"{name}: expected shape ({M}, 2), got {x.shape}")
        if np.isinf(x).any():
            raise ValueError(f"{name}: contains inf")
        out.append(x)
    return out[0], out[1], out[2]


def check_limits(q_lower, q_upper, n: int | None = None) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Optional (n,) joint limits as arrays (None stays None)."""
    out: list[np.ndarray | None] = []
    for name, v in (("q_lower", q_lower), ("q_upper", q_upper)):
        if v is None:
            out.append(None)
            continue
        v = np.asarray(v, dtype=float)
        if v.ndim != 1 or (n is not None and v.shape != (n,)) or np.isnan(v).any():
            raise ValueError(f"{name}: expected ({n if n is not None else 'n'},) numbers, got shape {v.shape}")
        out.append(v)
    return out[0], out[1]
