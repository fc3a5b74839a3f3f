"""Small chart and progress helpers for the benchmarks: OpenCV drawing, no matplotlib.

- :func:`line_chart` — lines with point markers over a few x values, linear or log y axis,
  legend on the right, written as a PNG;
- :class:`Progress` — a one-line progress bar on stderr (``Progress(total, what)``,
  ``.update(k=1)``), the same interface as the one in ``benchmarks/compare.py``.

OpenCV's Hershey fonts are ASCII only: labels are transliterated (σ → sigma, ± → +-, …).
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

# BGR, distinguishable on white and in grey scale order.
PALETTE = [(200, 110, 30), (40, 130, 240), (60, 160, 40), (50, 50, 210), (160, 70, 160),
           (30, 170, 200), (110, 110, 110), (140, 60, 30)]
_ASCII = {"σ": "sigma", "±": "+-", "×": "x", "–": "-", "—": "-", "≤": "<=", "≥": ">=", "µ": "u",
          "μ": "u", "λ": "lambda", "°": " deg", "→": "->", "·": "*", "’": "'", "θ": "theta", "%": "%"}

FONT = 0  # cv2.FONT_HERSHEY_SIMPLEX


def ascii_text(s: str) -> str:
    """``s`` with the symbols OpenCV cannot draw spelled out (others become '?')."""
    out = "".join(_ASCII.get(ch, ch) for ch in str(s))
    return out.encode("ascii", "replace").decode("ascii")


def nice_ticks(lo: float, hi: float, n: int = 6) -> np.ndarray:
    """About ``n`` round tick values (1, 2, 5 × 10^k steps) covering [lo, hi]."""
    if not (np.isfinite(lo) and np.isfinite(hi)) or hi <= lo:
        return np.array([lo])
    raw = (hi - lo) / max(n - 1, 1)
    mag = 10.0 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw)
    start = math.ceil(lo / step - 1e-9) * step
    ticks = np.arange(start, hi + 1e-9 * step, step)
    return np.round(ticks, 12)


def log_ticks(lo: float, hi: float) -> np.ndarray:
    """Tick values for a log axis over [lo, hi] (> 0): decades, with 2 and 5 on short ranges."""
    a, b = math.floor(math.log10(lo)), math.ceil(math.log10(hi))
    span = math.log10(hi / lo)
    mults = (1, 1.5, 2, 3, 4, 5, 6, 7, 8, 9) if span < 1.2 else (1, 2, 5) if span <= 3 else (1,)
    ticks = [m * 10.0**d for d in range(a, b + 1) for m in mults]
    return np.array([t for t in ticks if lo * (1 - 1e-9) <= t <= hi * (1 + 1e-9)])


def _fmt_tick(v: float) -> str:
    if v == 0:
        return "0"
    if abs(v) >= 1e4 or abs(v) < 1e-3:
        return f"{v:.0e}"
    return f"{v:.4g}"


def line_chart(path: str | Path | None, title: str, xlabel: str, ylabel: str,
               series: dict[str, tuple], logy: bool = False, *, ylim: tuple[float, float] | None = None,
               hlines: list[tuple[float, str]] | None = None, styles: dict[str, dict] | None = None,
               size: tuple[int, int] = (820, 460), xticks=None) -> np.ndarray:
    """Draw a line chart and write it as a PNG.

    Args:
        path: output file (``.png``); None only returns the image.
        title, xlabel, ylabel: text (transliterated to ASCII).
        series: ``{label: (x, y)}`` with equal-length sequences; NaN/None y values leave gaps
            (and on a log axis, values ≤ 0 too).
        logy: logarithmic y axis.
        ylim: (low, high) y range, either may be None; default the data's range with a margin
            (0-based for linear axes whose data are all ≥ 0). Points outside are drawn on the
            border as hollow markers.
        hlines: dashed reference lines ``[(y, label), ...]``.
        styles: per label ``{"color": (b, g, r), "dashed": bool, "thickness": int}``.
        size: (width, height) in pixels.
        xticks: tick positions; default the distinct x values when there are ≤ 12, else round ticks.

    Returns:
        The (height, width, 3) BGR image.
    """
    import cv2

    styles = styles or {}
    hlines = hlines or []
    W, H = size
    img = np.full((H, W, 3), 255, np.uint8)
    clean: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for label, xy in series.items():
        x = np.asarray(xy[0], dtype=float)
        y = np.array([np.nan if v is None else v for v in xy[1]], dtype=float)
        if x.shape != y.shape or x.ndim != 1:
            raise ValueError(f"series {label!r}: x and y must be 1-D of equal length")
        if logy:
            y = np.where(y > 0, y, np.nan)
        clean[label] = (x, y)
    xs = np.concatenate([v[0] for v in clean.values()]) if clean else np.zeros(1)
    ys = np.concatenate([v[1] for v in clean.values()] + [np.array([h for h, _ in hlines], float)]) \
        if clean or hlines else np.zeros(1)
    ys = ys[np.isfinite(ys)]
    if logy:
        ys = ys[ys > 0]
    xlo, xhi = (float(np.nanmin(xs)), float(np.nanmax(xs))) if xs.size else (0.0, 1.0)
    if xhi <= xlo:
        xlo, xhi = xlo - 0.5, xhi + 0.5
    pad = 0.04 * (xhi - xlo)
    xlo, xhi = xlo - pad, xhi + pad
    fixed_lo, fixed_hi = (None, None) if ylim is None else ylim
    if fixed_lo is not None:
        ys = ys[ys >= fixed_lo]
    if fixed_hi is not None:
        ys = ys[ys <= fixed_hi]
    if ys.size == 0:
        ylo, yhi = (0.1, 10.0) if logy else (0.0, 1.0)
    elif logy:
        ylo, yhi = float(ys.min()), float(ys.max())
        ylo, yhi = 10 ** (math.floor(math.log10(ylo) * 4) / 4), 10 ** (math.ceil(math.log10(yhi) * 4) / 4)
        if yhi <= ylo:
            ylo, yhi = ylo / 2, yhi * 2
    else:
        ylo, yhi = float(ys.min()), float(ys.max())
        if ylo >= 0 and ylo < 0.5 * yhi:
            ylo = 0.0
        if yhi <= ylo:
            ylo, yhi = ylo - 0.5, yhi + 0.5
        span = yhi - ylo
        yhi += 0.06 * span
        ylo = ylo if ylo == 0.0 else ylo - 0.06 * span
    ylo = ylo if fixed_lo is None else float(fixed_lo)
    yhi = yhi if fixed_hi is None else float(fixed_hi)
    if yhi <= ylo or (logy and ylo <= 0):
        raise ValueError(f"line_chart: bad y range ({ylo}, {yhi})")

    # Layout: legend on the right, as wide as its longest label.
    fs, small = 0.45, 0.42
    labels = [ascii_text(k) for k in clean] + [ascii_text(t) for _, t in hlines if t]
    legend_w = max([cv2.getTextSize(s, FONT, small, 1)[0][0] for s in labels] + [0]) + 46 if labels else 0
    L, R, T, B = 78, 18 + legend_w, 44, 56
    x0, x1, y0, y1 = L, W - R, T, H - B
    if x1 - x0 < 100:
        raise ValueError("line_chart: labels too long for the width; pass a larger size")

    def X(v):
        return x0 + (x1 - x0) * (v - xlo) / (xhi - xlo)

    def Y(v):
        if logy:
            t = (math.log10(v) - math.log10(ylo)) / (math.log10(yhi) - math.log10(ylo))
        else:
            t = (v - ylo) / (yhi - ylo)
        return y1 - (y1 - y0) * t

    grid, axis, text = (228, 228, 228), (70, 70, 70), (30, 30, 30)
    yt = log_ticks(ylo, yhi) if logy else nice_ticks(ylo, yhi)
    for v in yt:
        if not (ylo - 1e-12 <= v <= yhi + 1e-12):
            continue
        y = int(round(Y(v)))
        cv2.line(img, (x0, y), (x1, y), grid, 1)
        s = _fmt_tick(v)
        tw = cv2.getTextSize(s, FONT, small, 1)[0][0]
        cv2.putText(img, s, (x0 - 8 - tw, y + 5), FONT, small, axis, 1, cv2.LINE_AA)
    ux = np.unique(xs[np.isfinite(xs)])
    xt = np.asarray(xticks, float) if xticks is not None else (ux if ux.size <= 12 else nice_ticks(xlo, xhi))
    for v in xt:
        x = int(round(X(v)))
        cv2.line(img, (x, y0), (x, y1), grid, 1)
        cv2.line(img, (x, y1), (x, y1 + 5), axis, 1)
        s = _fmt_tick(v)
        tw = cv2.getTextSize(s, FONT, small, 1)[0][0]
        cv2.putText(img, s, (x - tw // 2, y1 + 20), FONT, small, axis, 1, cv2.LINE_AA)
    cv2.rectangle(img, (x0, y0), (x1, y1), axis, 1)

    # Title, x label, rotated y label.
    cv2.putText(img, ascii_text(title), (x0, 26), FONT, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    s = ascii_text(xlabel)
    tw = cv2.getTextSize(s, FONT, fs, 1)[0][0]
    cv2.putText(img, s, ((x0 + x1) // 2 - tw // 2, H - 14), FONT, fs, text, 1, cv2.LINE_AA)
    s = ascii_text(ylabel)
    (tw, th), base = cv2.getTextSize(s, FONT, fs, 1)
    tw = min(tw, y1 - y0)
    lab = np.full((th + base + 4, max(tw, 1) + 4, 3), 255, np.uint8)
    cv2.putText(lab, s, (2, th + 2), FONT, fs, text, 1, cv2.LINE_AA)
    lab = cv2.rotate(lab, cv2.ROTATE_90_COUNTERCLOCKWISE)
    lh, lw = lab.shape[:2]
    top = max(0, (y0 + y1) // 2 - lh // 2)
    lh = min(lh, H - top)
    img[top:top + lh, 8:8 + lw] = np.minimum(img[top:top + lh, 8:8 + lw], lab[:lh])

    def dashed(p, q, colour, thickness=1, on=7, off=5):
        p, q = np.asarray(p, float), np.asarray(q, float)
        n = np.linalg.norm(q - p)
        if n < 1:
            return
        u = (q - p) / n
        t = 0.0
        while t < n:
            a, b = p + u * t, p + u * min(t + on, n)
            cv2.line(img, tuple(int(round(c)) for c in a), tuple(int(round(c)) for c in b), colour,
                     thickness, cv2.LINE_AA)
            t += on + off

    lx = x1 + 12
    ly = y0 + 12
    for y, label in hlines:
        if not (ylo <= y <= yhi) or (logy and y <= 0):
            continue
        yy = Y(y)
        dashed((x0, yy), (x1, yy), (150, 150, 150))
        if label:
            dashed((lx, ly - 4), (lx + 26, ly - 4), (150, 150, 150), on=5, off=3)
            cv2.putText(img, ascii_text(label), (lx + 32, ly), FONT, small, text, 1, cv2.LINE_AA)
            ly += 20

    for j, (label, (x, y)) in enumerate(clean.items()):
        st = styles.get(label, {})
        colour = tuple(int(c) for c in st.get("color", PALETTE[j % len(PALETTE)]))
        thick = int(st.get("thickness", 2))
        order = np.argsort(x, kind="stable")
        x, y = x[order], y[order]
        inside = (y >= ylo) & (y <= yhi)
        yc = np.clip(y, ylo, yhi)
        pts = [(X(a), Y(b)) if np.isfinite(a) and np.isfinite(b) else None for a, b in zip(x, yc)]
        for p, q in zip(pts[:-1], pts[1:]):
            if p is None or q is None:
                continue
            if st.get("dashed"):
                dashed(p, q, colour, thick)
            else:
                cv2.line(img, tuple(int(round(c)) for c in p), tuple(int(round(c)) for c in q), colour,
                         thick, cv2.LINE_AA)
        for p, ok in zip(pts, inside):
            if p is not None:
                c = tuple(int(round(v)) for v in p)
                if ok:
                    cv2.circle(img, c, 4, colour, -1, cv2.LINE_AA)
                else:  # clipped to the border
                    cv2.circle(img, c, 5, (255, 255, 255), -1, cv2.LINE_AA)
                    cv2.circle(img, c, 5, colour, 2, cv2.LINE_AA)
        if st.get("dashed"):
            dashed((lx, ly - 4), (lx + 26, ly - 4), colour, thick, on=5, off=3)
        else:
            cv2.line(img, (lx, ly - 4), (lx + 26, ly - 4), colour, thick, cv2.LINE_AA)
        cv2.circle(img, (lx + 13, ly - 4), 4, colour, -1, cv2.LINE_AA)
        cv2.putText(img, ascii_text(label), (lx + 32, ly), FONT, small, text, 1, cv2.LINE_AA)
        ly += 20
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(path), img):
            raise OSError(f"could not write {path}")
    return img


def stack_images(images: list[np.ndarray], ncols: int = 2) -> np.ndarray:
    """Tile equally sized BGR images into a grid (white where a cell is empty)."""
    if not images:
        raise ValueError("stack_images: no images")
    h, w = images[0].shape[:2]
    nrows = (len(images) + ncols - 1) // ncols
    out = np.full((nrows * h, ncols * w, 3), 255, np.uint8)
    for k, im in enumerate(images):
        r, c = divmod(k, ncols)
        out[r * h:r * h + im.shape[0], c * w:c * w + im.shape[1]] = im[:h, :w]
    return out


def rounded(x):
    """JSON-ready copy of nested dicts/lists: floats to 5 significant digits, NaN/inf → None,
    numpy scalars and arrays → Python (keeps benchmark reports small and valid JSON)."""
    if isinstance(x, np.ndarray):
        return rounded(x.tolist())
    if isinstance(x, dict):
        return {k: rounded(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [rounded(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return None if not np.isfinite(x) else float(f"{float(x):.5g}")
    if isinstance(x, (np.integer, np.bool_)):
        return x.item()
    return x


class Progress:
    """A one-line progress bar on stderr: ``Progress(total, what)``, then ``.update(k=1)``.

    On a terminal the line is redrawn in place (at most 4 times a second, and at the end); when
    stderr is a file, a line is written at every 10 %.
    """

    def __init__(self, total: int, what: str, stream=None):
        self.total, self.what, self.done = int(total), what, 0
        self.stream = sys.stderr if stream is None else stream
        self.t0 = time.perf_counter()
        self._shown = -1.0
        self._decile = -1
        isatty = getattr(self.stream, "isatty", None)
        self._tty = bool(isatty and isatty())
        self._closed = False
        self._draw(force=True)

    def update(self, k: int = 1) -> None:
        self.done += k
        self._draw(force=self.done >= self.total)

    def close(self) -> None:
        """End the line (also done automatically when ``done`` reaches ``total``)."""
        if not self._closed:
            self._draw(force=True, final=True)

    def _draw(self, force: bool = False, final: bool = False) -> None:
        if self._closed:
            return
        f = min(self.done / self.total, 1.0) if self.total > 0 else 1.0
        el = time.perf_counter() - self.t0
        if self._tty:
            if not force and el - self._shown < 0.25:
                return
        else:
            decile = int(10 * f)
            if not force and decile == self._decile:
                return
            if self.done < self.total and not final and decile == self._decile:
                return
            self._decile = decile
        self._shown = el
        eta = el / f - el if f > 0 else float("nan")
        bar = "#" * int(30 * f) + "-" * (30 - int(30 * f))
        eta_s = f"eta {eta:4.0f} s" if np.isfinite(eta) else "eta    ? s"
        line = f"{self.what} [{bar}] {self.done}/{self.total} {el:5.0f} s, {eta_s}"
        end = self.done >= self.total or final
        self.stream.write(("\r" + line) if self._tty else (line + "\n"))
        if end:
            if self._tty:
                self.stream.write("\n")
            self._closed = True
        self.stream.flush()
