"""Recorded stereo images (``projkin-images/1``, docs/interface.md) → trial data (``projkin-trials/1``).

An image folder holds one index file and the image pairs it names (paths relative to the index).
The index says how each marker is found: an ArUco tag by id, or a bright disc on a dark plate
seeded by its position in the first sample and followed from sample to sample. Every image is
read, the markers are detected in it, and lost markers become NaN (``null`` in the trial file).

Image paths must stay inside the index's folder. An image's size is read from its header before
it is decoded: files over ``MAX_IMAGE_BYTES`` or images over ``MAX_IMAGE_PIXELS`` are refused
naming the cap (docs/cli.md, "Caps"), and the decoder's own messages (libpng's) go into the
error, never to stderr.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from projkin import io as pio
from projkin.io.camera_names import parse_camera_names
from projkin.io.checks import Where, as_list, as_object, check_format, integer, require, show
from projkin.trials import TrialData
from projkin.vision.blobs import DetectorConfig, as_gray, assign_blobs, find_blobs, local_threshold
from projkin.vision.discs import detect_discs
from projkin.vision.tags import aruco_dictionary, detect_tags

FORMAT_IMAGES = "projkin-images/1"
#: Pixels per image at most (width × height): 50 megapixels, beyond any machine-vision camera.
MAX_IMAGE_PIXELS = 50_000_000
#: Bytes per image file at most (an uncompressed 50-megapixel colour image is 150 MB).
MAX_IMAGE_BYTES = 256 * 2**20

__all__ = [
    "FORMAT_IMAGES",
    "MarkerSpec",
    "ImageIndex",
    "ImageSample",
    "load_index",
    "read_image",
    "image_size",
    "MAX_IMAGE_PIXELS",
    "MAX_IMAGE_BYTES",
    "MarkerFinder",
    "check_images",
    "trials_from_images",
]


@dataclass
class MarkerSpec:
    """How to find the markers.

    Attributes:
        kind: ``"aruco"`` or ``"blobs"``.
        dictionary: ArUco dictionary name (aruco).
        ids: (M,) tag ids, marker i is tag ``ids[i]`` (aruco).
        seeds: ``{"left": (M, 2), "right": (M, 2)}`` marker positions in the first sample, NaN for
            a marker not seen there (blobs).
    """

    kind: str
    dictionary: str = ""
    ids: list[int] = field(default_factory=list)
    seeds: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass
class ImageSample:
    q: np.ndarray
    joint: int  # -1 for null
    left: Path  # the first camera's image, whatever its name
    right: Path  # the second's
    more: dict[str, Path] = field(default_factory=dict)  # the images of the cameras after the first two


def sample_files(sample: ImageSample, cameras) -> dict[str, Path]:
    """The sample's image file of every camera, by name (``cameras``: the index's names)."""
    return {cameras[0]: sample.left, cameras[1]: sample.right, **{c: sample.more[c] for c in cameras[2:]}}


@dataclass
class ImageIndex:
    path: Path
    n_markers: int
    markers: MarkerSpec
    samples: list[ImageSample]
    reference_q: np.ndarray | None = None
    meta: dict = field(default_factory=dict)  # other top-level fields (e.g. joint_types), kept
    camera_names: list[str] = field(default_factory=lambda: ["left", "right"])


_INDEX_KEYS = ("format", "n_markers", "markers", "reference_q", "samples", "cameras")


def _marker_spec(x: Any, w, n_markers: int, cameras=("left", "right")) -> MarkerSpec:
    obj = as_object(x, w, 'an object {"aruco": DICT, "ids": [...]} or {"blobs": {"left": ..., "right": ...}}')
    if "aruco" in obj:
        name = obj["aruco"]
        if not isinstance(name, str):
            raise w.key("aruco").error(f'expected a dictionary name such as "DICT_4X4_50", got {show(name)}')
        try:
            aruco_dictionary(name)
        except ValueError as e:
            raise w.key("aruco").error(str(e)) from None
        ids = as_list(require(obj, "ids", w, "the tag id of each marker"), w.key("ids"), "a list of tag ids", n_markers)
        ids = [integer(v, w.key("ids").index(i), 0, None, "a tag id") for i, v in enumerate(ids)]
        if len(set(ids)) != len(ids):
            raise w.key("ids").error(f"repeated tag id in {ids}")
        return MarkerSpec("aruco", dictionary=name, ids=ids)
    if "blobs" in obj:
        b = as_object(obj["blobs"], w.key("blobs"), 'an object {"left": [[u, v], ...], "right": [...]}')
        seeds = {
            cam: pio.parse_points(
                require(b, cam, w.key("blobs"), "marker positions in the first sample"),
                w.key("blobs").key(cam),
                n_markers,
            )
            for cam in cameras
        }
        return MarkerSpec("blobs", seeds=seeds)
    raise w.error('expected "aruco" (with "ids") or "blobs"')


def load_index(path: str | os.PathLike) -> ImageIndex:
    """Load and validate a ``projkin-images/1`` index; image paths are resolved, not yet read."""
    path = Path(path)
    obj = pio.load_json(path, "image index")
    w = Where(str(path))
    obj = check_format(obj, w, FORMAT_IMAGES)
    n_markers = integer(
        require(obj, "n_markers", w, "the number of markers"), w.key("n_markers"), 1, None, "a positive integer"
    )
    cameras = parse_camera_names(obj.get("cameras"), w.key("cameras"))
    markers = _marker_spec(require(obj, "markers", w, "how to find the markers"), w.key("markers"), n_markers, cameras)
    pio.CLI_CAPS.check(w.key("n_markers"), "markers", n_markers)
    raw = as_list(require(obj, "samples", w, "a list of samples"), w.key("samples"), "a list of samples")
    if not raw:
        raise w.key("samples").error("empty, expected at least one sample")
    pio.CLI_CAPS.check(w.key("samples"), "samples", len(raw))
    samples: list[ImageSample] = []
    n_joints = 0  # from samples[0]
    for s, sample in enumerate(raw):
        ws = w.key("samples").index(s)
        sample = as_object(sample, ws, 'a sample {"q": [...], "joint": i, "left": "...", "right": "..."}')
        raw_q = as_list(require(sample, "q", ws, "joint readings"), ws.key("q"), "a list of joint angles")
        if s == 0:
            n_joints = len(raw_q)
            if n_joints == 0:
                raise ws.key("q").error("empty, expected at least one joint angle")
            pio.CLI_CAPS.check(ws.key("q"), "joints", n_joints)
        q = pio.parse_joints(raw_q, ws.key("q"), n_joints)
        j = require(sample, "joint", ws, "a joint index or null")
        joint = -1 if j is None else integer(j, ws.key("joint"), 0, n_joints - 1, "a joint index or null")
        files = []
        for cam in cameras:
            name = require(sample, cam, ws, "an image path")
            if not isinstance(name, str) or not name:
                raise ws.key(cam).error(f"expected an image path relative to the index, got {show(name)}")
            files.append(_inside(path.parent, name, ws.key(cam)))
        more = dict(zip(cameras[2:], files[2:], strict=True))
        samples.append(ImageSample(q=q, joint=joint, left=files[0], right=files[1], more=more))
    reference_q = None
    if obj.get("reference_q") is not None:
        reference_q = pio.parse_joints(obj["reference_q"], w.key("reference_q"), n_joints)
    return ImageIndex(
        path=path,
        n_markers=n_markers,
        markers=markers,
        samples=samples,
        reference_q=reference_q,
        meta={k: v for k, v in obj.items() if k not in _INDEX_KEYS},
        camera_names=cameras,
    )


def _inside(folder: Path, name: str, where) -> Path:
    """``folder / name``, refused (ValueError at ``where``) when it leads outside ``folder``
    (an absolute path, ``..``, or a symlink out of it)."""
    p = folder / name
    try:
        inside = p.resolve().is_relative_to(folder.resolve())
    except (OSError, RuntimeError):  # a symlink loop
        inside = False
    if Path(name).is_absolute() or not inside:
        raise where.error(f"{name!r} is outside the index's folder (image paths are relative to it, inside it)")
    return p


def image_size(path: str | os.PathLike) -> tuple[int, int] | None:
    """(width, height) from the image file's header, without decoding it; None when the
    header is not one Pillow knows (the decoder then has the last word)."""
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - Pillow comes with matplotlib and viser
        return None
    try:
        Image.MAX_IMAGE_PIXELS = None  # our own cap below, with our own message
        with Image.open(path) as im:
            return int(im.size[0]), int(im.size[1])
    except Exception:  # not an image Pillow identifies (or a truncated header)
        return None


_stderr_lock = threading.Lock()


@contextlib.contextmanager
def _decoder_messages() -> Iterator[list[str]]:
    """What C libraries write to stderr meanwhile (libpng's "libpng error: ..."), caught into
    the list yielded, never shown: the CLI's stderr carries one line per error."""
    caught: list[str] = []
    with _stderr_lock, tempfile.TemporaryFile() as sink:
        try:
            saved = os.dup(2)
        except OSError:  # no stderr at all
            yield caught
            return
        try:
            os.dup2(sink.fileno(), 2)
            yield caught
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            caught += [line for line in sink.read(4096).decode("utf-8", "replace").splitlines() if line.strip()]


def check_caps(p: Path) -> None:
    """ValueError naming ``p`` when it is not a file, or over ``MAX_IMAGE_BYTES`` or (by its
    header) ``MAX_IMAGE_PIXELS``; nothing is decoded."""
    if not p.is_file():
        raise ValueError(f"{p}: image file not found" if not p.exists() else f"{p}: not a file")
    n_bytes = p.stat().st_size
    if n_bytes > MAX_IMAGE_BYTES:
        raise ValueError(f"{p}: {n_bytes} bytes, more than the cap of {MAX_IMAGE_BYTES} bytes per image file")
    size = image_size(p)
    if size is not None and size[0] * size[1] > MAX_IMAGE_PIXELS:
        raise ValueError(f"{p}: {size[0]}x{size[1]} pixels, more than the cap of {MAX_IMAGE_PIXELS} pixels per image")


def read_image(path: str | os.PathLike) -> np.ndarray:
    """(H, W) uint8 grayscale image; ValueError naming the file when missing, unreadable, or
    over the caps (``MAX_IMAGE_BYTES``, ``MAX_IMAGE_PIXELS``: checked before decoding)."""
    p = Path(path)
    check_caps(p)
    data = np.fromfile(str(p), dtype=np.uint8)  # imread gives no reason for a failure
    img: np.ndarray | None = None
    with _decoder_messages() as said:
        try:
            img = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE) if data.size else None
        except cv2.error as e:  # OpenCV's own pixel limit, a corrupt header
            said.append(str(e).strip().splitlines()[-1])
    if img is None:
        why = f": {said[0]}" if said else ""
        raise ValueError(f"{p}: cannot read the image (not an image file OpenCV can decode, or truncated){why}")
    if img.shape[0] * img.shape[1] > MAX_IMAGE_PIXELS:  # a format Pillow could not size
        raise ValueError(
            f"{p}: {img.shape[1]}x{img.shape[0]} pixels, more than the cap of {MAX_IMAGE_PIXELS} pixels per image"
        )
    return img


class MarkerFinder:
    """Finds the ordered markers of one camera, frame after frame.

    ArUco tags are found by id in every frame. Discs are matched to a prediction — the model's
    when given, else the previous frame's positions moved by the plate's median shift — and
    their centroids corrected for perspective (all discs on one plate, :func:`detect_discs`).

    Args:
        spec: the markers.
        n_markers: M.
        camera: ``"left"`` or ``"right"`` (which seeds to start from).
        config: blob detector parameters; the threshold is chosen per image (Otsu) when None.
    """

    def __init__(self, spec: MarkerSpec, n_markers: int, camera: str, config: DetectorConfig | None = None) -> None:
        self.spec = spec
        self.n_markers = n_markers
        self.config = config
        self.last = spec.seeds[camera].copy() if spec.kind == "blobs" else np.full((n_markers, 2), np.nan)

    def _config(self, gray: np.ndarray, guess: np.ndarray) -> DetectorConfig:
        """The given config, else one whose threshold sits halfway between the discs' peak and
        the plate around them near the guesses (a lit floor or arm elsewhere in the image must not
        set it); Otsu's threshold of the whole image without guesses."""
        if self.config is not None:
            return self.config
        level = local_threshold(gray, guess)
        if level is not None:
            return DetectorConfig(threshold=level)
        t, _ = cv2.threshold(gray, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
        return DetectorConfig(threshold=float(max(t, 40.0)))

    def find(self, image: np.ndarray, predicted: np.ndarray | None = None) -> np.ndarray:
        """(M, 2) marker positions in ``image``, NaN where lost."""
        if self.spec.kind == "aruco":
            return detect_tags(image, self.spec.dictionary, self.spec.ids)
        gray = as_gray(image)
        guess = self.last.copy()
        if predicted is not None:
            predicted = np.asarray(predicted, float)
            ok = np.isfinite(predicted).all(axis=1)
            guess[ok] = predicted[ok]
        config = self._config(gray, guess)
        blobs = _on_dark(gray, find_blobs(gray, config), config.threshold)
        # Spacing between markers bounds how far a match may be from its guess.
        g = guess[np.isfinite(guess).all(axis=1)]
        spacing = np.min([np.hypot(*(a - b)) for i, a in enumerate(g) for b in g[i + 1 :]]) if len(g) > 1 else 50.0
        reach = max(0.45 * spacing, 4.0)
        moved = _plate_motion(blobs, guess, reach)
        matched = assign_blobs(blobs, moved, reach)
        found = detect_discs(gray, matched, config)
        ok = np.isfinite(found).all(axis=1)
        self.last[ok] = found[ok]
        return found


def _on_dark(gray: np.ndarray, blobs: np.ndarray, threshold: float) -> np.ndarray:
    """The blobs that sit on a dark surround, as discs on a black plate do (highlights on a lit
    arm or floor do not): most of a ring just outside the blob is below half the threshold."""
    if len(blobs) == 0:
        return blobs
    binary = (gray > threshold).astype(np.uint8)
    _, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
    H, W = gray.shape
    keep = []
    a = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    for u, v in blobs:
        k = labels[int(np.clip(round(v), 0, H - 1)), int(np.clip(round(u), 0, W - 1))]
        r = np.sqrt(stats[k, cv2.CC_STAT_AREA] / np.pi) if k > 0 else 2.0
        ring_r = 1.6 * r + 2.5
        us = np.clip(np.round(u + ring_r * np.cos(a)).astype(int), 0, W - 1)
        vs = np.clip(np.round(v + ring_r * np.sin(a)).astype(int), 0, H - 1)
        keep.append(np.mean(gray[vs, us] < 0.5 * threshold) >= 0.75)
    return blobs[np.array(keep, bool)]


def _plate_motion(blobs: np.ndarray, guess: np.ndarray, reach: float) -> np.ndarray:
    """The guesses moved as the plate moved since: of all 2D similarities (rotation, scale,
    shift) taking two guessed markers onto two blobs, and all shifts taking one onto one, the one
    that brings the most guesses within ``reach`` of a blob (least total distance among ties).
    Markers move together, so this survives moves larger than their spacing, where matching each
    marker to its nearest blob would swap them.

    Returns:
        (M, 2) moved guesses (NaN rows stay NaN).
    """
    ok = np.isfinite(guess).all(axis=1)
    g = guess[ok]
    if len(g) == 0 or len(blobs) == 0:
        return guess.copy()
    gc = g[:, 0] + 1j * g[:, 1]
    bc = blobs[:, 0] + 1j * blobs[:, 1]
    cands = [(1.0 + 0j, 0j)]  # z -> a z + t
    cands += [(1.0 + 0j, b - z) for z in gc for b in bc]
    for i in range(len(gc)):
        for j in range(len(gc)):
            if i == j:
                continue
            for a_ in range(len(bc)):
                for b_ in range(len(bc)):
                    if a_ == b_:
                        continue
                    a = (bc[b_] - bc[a_]) / (gc[j] - gc[i])
                    if 0.6 < abs(a) < 1.6 and abs(np.angle(a)) < 0.8:  # a plate turns and scales little per step
                        cands.append((a, bc[a_] - a * gc[i]))
    best, best_key = cands[0], (-1, 0.0)
    for a, t in cands:
        moved = a * gc + t
        d = np.abs(moved[:, None] - bc[None, :]).min(axis=1)
        hit = d <= reach
        key = (int(hit.sum()), -float(d[hit].sum()) - 0.01 * abs(t + (a - 1) * gc.mean()))
        if key > best_key:
            best, best_key = (a, t), key
    a, t = best
    out = guess.copy()
    moved = a * gc + t
    out[ok] = np.c_[moved.real, moved.imag]
    return out


def _visit_order(q: np.ndarray) -> list[int]:
    """Samples in an order of small steps (greedy nearest neighbour in joint space from the
    first sample), so that tracking discs never has to jump from one trial motion's end to the
    next one's start."""
    todo = list(range(1, len(q)))
    order = [0]
    while todo:
        d = [np.abs(q[i] - q[order[-1]]).sum() for i in todo]
        order.append(todo.pop(int(np.argmin(d))))
    return order


def _guess(memory: dict[int, np.ndarray], q: np.ndarray, s: int, last: np.ndarray) -> np.ndarray:
    """Where the markers of sample ``s`` should be: their positions in the nearest sample already
    seen (in joint space); a marker lost there comes from the nearest sample where it was found,
    moved by the other markers' median displacement between the two samples."""
    seen = sorted(memory, key=lambda k: np.abs(q[k] - q[s]).sum())
    near = memory[seen[0]]
    guess = near.copy()
    for m in np.flatnonzero(~np.isfinite(near).all(axis=1)):
        for k in seen[1:]:
            old = memory[k]
            if not np.isfinite(old[m]).all():
                continue
            both = np.isfinite(old).all(axis=1) & np.isfinite(near).all(axis=1)
            guess[m] = old[m] + (np.median(near[both] - old[both], axis=0) if both.any() else 0.0)
            break
        else:
            guess[m] = last[m]
    return guess


def check_images(index: ImageIndex) -> None:
    """Before any detection: every image file exists, is within the caps (by its header) and
    starts like an image OpenCV reads (ValueError naming the first one that does not), so a bad
    folder fails at once."""
    for sample in index.samples:
        for p in sample_files(sample, index.camera_names).values():
            check_caps(p)
            if not cv2.haveImageReader(str(p)):
                raise ValueError(f"{p}: cannot read the image (not an image file OpenCV can decode)")


def trials_from_images(index: ImageIndex, progress: Callable[[int, int], None] | None = None) -> TrialData:
    """Detect the markers in every image of ``index``.

    Args:
        index: from :func:`load_index`.
        progress: called as ``progress(done, total)`` after each stereo pair.

    Returns:
        TrialData (image size of the left images; NaN for lost markers).
    """
    check_images(index)
    S, M = len(index.samples), index.n_markers
    q = np.array([s.q for s in index.samples])
    names = list(index.camera_names)
    points = {cam: np.full((S, M, 2), np.nan) for cam in names}
    finders = {cam: MarkerFinder(index.markers, M, cam) for cam in names}
    sizes: dict[str, tuple[int, int]] = {}
    order = _visit_order(q) if index.markers.kind == "blobs" else list(range(S))
    # Discs are followed from the nearest sample already seen, not from the last one read.
    memory: dict[str, dict[int, np.ndarray]] = {cam: {} for cam in names}
    for done, s in enumerate(order):
        sample = index.samples[s]
        files = sample_files(sample, names)
        for cam, out in points.items():
            file = files[cam]
            img = read_image(file)
            size = (img.shape[1], img.shape[0])
            if sizes.setdefault(cam, size) != size:
                raise ValueError(
                    f"{file}: image size {size[0]}x{size[1]}, but the first {cam} image is "
                    f"{sizes[cam][0]}x{sizes[cam][1]}"
                )
            finder = finders[cam]
            if memory[cam]:
                finder.last = _guess(memory[cam], q, s, finder.last)
            out[s] = finder.find(img)
            memory[cam][s] = out[s].copy()
        if progress is not None:
            progress(done + 1, S)
    meta = dict(index.meta)
    meta["source_images"] = str(index.path.name)
    return TrialData(
        image_size=sizes[names[0]],
        q=q,
        joint=np.array([s.joint for s in index.samples]),
        left=points[names[0]],
        right=points[names[1]],
        reference_q=index.reference_q,
        meta=meta,
        camera_names=names,
        more={cam: points[cam] for cam in names[2:]},
    )
