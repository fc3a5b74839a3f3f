"""The labs' servo periods in worker processes: flat camera images, marker detection, the servo
controller's step, display images with overlays and their JPEG encoding, off the server's
interpreter lock.

The browser lab is one Python process: with a class servoing, its interpreter lock, not the
cores, limits the updates it sends. The work on pixels (drawing two 1024×768 measurement images,
detecting the markers in them, composing the display images, encoding them as JPEG) and the
servo controller's step are half of an update's CPU and need no lab state beyond a few small
arrays and the controller itself, so they run here, one process per core. Only small messages
cross: marker and arm points in, detections out; joint readings and detections in, the velocity
command out; overlays in, JPEG bytes out. The measurement images and the controller (with its
state: adaptive gain, Broyden estimate) stay in the worker.

:class:`WorkerPool` is the pool (one per server); :class:`LabWorker` is one lab's share of it,
which :class:`app.lab.Lab` uses for its flat images and its servo controller when the server
gives it one (a scripted lab, ``app.headless`` and the parts tests run all in their own process,
as before). The realistic renderer's images are made in the server process (its GL thread);
their labs' controllers still step in the workers.
"""

from __future__ import annotations

import concurrent.futures
import copy
import itertools
import multiprocessing
import os
import pickle
import threading
from dataclasses import dataclass

import numpy as np

#: JPEG quality of the display images (the GUI's image widgets) and of the frustum textures.
DISPLAY_JPEG_QUALITY = 80
TEXTURE_JPEG_QUALITY = 75
#: Captures whose measurement images a worker keeps per lab (a held-out or target capture may
#: come after the frame on screen); an older one is drawn again when it must be shown.
KEPT_CAPTURES = 3


@dataclass
class Encoded:
    """A display image already encoded: what a Viser image widget or frustum sends.

    Attributes:
        data: JPEG bytes.
        shape: (h, w, 3) of the image they encode.
    """

    data: bytes
    shape: tuple[int, int, int]


# --- The worker process ------------------------------------------------------------------------

class _LabImages:
    """One lab's rendering set-up and its last measurement images (in the worker)."""

    def __init__(self, views, render_config, detector, seed: int) -> None:
        self.views, self.render_config, self.detector = views, render_config, detector
        # The worker's own noise generator: the lab's (targets, plans) is not consumed here.
        self.rng = np.random.default_rng([int(seed), 11])
        # capture id -> both cameras' (H, W) uint8 images, the last few (not stacked: a copy of
        # 1.5 MB per servo period that only the rare "images" request needs)
        self.images: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def render(self, capture_id: int, markers_world, arm_points, jitter_px) -> tuple[np.ndarray, np.ndarray]:
        """Both cameras' images of markers (M, 3) and the arm's polyline (K, 3); or, per camera
        and over the S sub-frames of an exposure (averaged: motion blur), (2, S, M, 3) and
        (2, S, K, 3) (the real camera: `app.render.render_exposure_view`)."""
        from projkin.sim.render.flat import render_view

        if np.ndim(markers_world) == 4:
            from app.render import render_exposure_view

            images = tuple(render_exposure_view(v, markers_world[c], arm_points[c], config=self.render_config,
                                                jitter_px=jitter_px, rng=self.rng)
                           for c, v in enumerate(self.views))
        else:
            images = tuple(
                render_view(v, markers_world, arm_points_world=arm_points, config=self.render_config,
                            jitter_px=jitter_px, rng=self.rng)
                for v in self.views)
        self.images[capture_id] = images
        while len(self.images) > KEPT_CAPTURES:
            del self.images[next(iter(self.images))]
        return images


def _encode(image: np.ndarray, quality: int) -> Encoded:
    import cv2

    ok, buf = cv2.imencode(".jpeg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR),
                           [int(cv2.IMWRITE_JPEG_QUALITY), int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return Encoded(buf.tobytes(), tuple(image.shape))


def _capture(lab: _LabImages, capture_id, markers_world, arm_points, jitter_px, windows) -> np.ndarray:
    from projkin.vision.blobs import detect_markers

    images = lab.render(capture_id, markers_world, arm_points, jitter_px)
    return np.stack([detect_markers(images[c], windows[c], lab.detector) for c in range(2)])


def _display(lab: _LabImages, capture_id, overlays, scale: float, rois, texture: bool):
    from app.render import compose

    if capture_id not in lab.images:
        return None  # no longer kept: the server asks for it to be drawn again
    images = [compose(lab.images[capture_id][c], ov, scale=scale, roi=rois[c]) for c, ov in enumerate(overlays)]
    shown = [_encode(im, DISPLAY_JPEG_QUALITY) for im in images]
    # Frustum textures: the same pictures at half size (a few centimetres in the 3-D scene).
    small = [_encode(np.ascontiguousarray(im[::2, ::2]), TEXTURE_JPEG_QUALITY) for im in images] if texture else None
    return shown, small


LOST = "the lab's worker process stopped and was started again"


def _known(labs: dict, lab_id: int) -> _LabImages:
    if lab_id not in labs:
        raise RuntimeError(LOST + ": its camera images are drawn again at the next capture")
    return labs[lab_id]


def _worker_main(conn) -> None:
    """Serve requests ``(id, op, lab_id, *args)`` until the pipe closes; answer ``(id, ok, value)``
    (``value`` the exception when not ``ok``)."""
    import cv2

    from projkin.threads import limit_process_blas

    cv2.setNumThreads(1)  # one process per core already
    limit_process_blas()
    labs: dict[int, _LabImages] = {}
    controllers: dict[int, object] = {}  # lab id -> its servo controller
    while True:
        try:
            rid, op, lab_id, *args = conn.recv()
        except (EOFError, OSError):
            return
        try:
            if op == "setup":
                labs[lab_id] = _LabImages(*args)
                out = None
            elif op == "capture":
                out = _capture(_known(labs, lab_id), *args)
            elif op == "capture_step":  # a servo period in one round trip: capture, then step
                q, times, capture_args = args[0], args[1], args[2:]
                if lab_id not in controllers:
                    raise RuntimeError(LOST + ": press Start servo again")
                det = _capture(_known(labs, lab_id), *capture_args)
                out = (det, controllers[lab_id].step(q, det[0], det[1], *times))
            elif op == "display":
                out = _display(_known(labs, lab_id), *args)
            elif op == "render":
                _known(labs, lab_id).render(*args)
                out = None
            elif op == "images":
                pair = _known(labs, lab_id).images.get(args[0])
                out = None if pair is None else np.stack(pair)
            elif op == "controller":
                controllers[lab_id] = pickle.loads(args[0])
                out = None
            elif op == "step":
                if lab_id not in controllers:
                    raise RuntimeError(LOST + ": press Start servo again")
                out = controllers[lab_id].step(*args)
            elif op == "ping":
                out = None
            elif op == "drop":
                labs.pop(lab_id, None)
                controllers.pop(lab_id, None)
                out = None
            elif op == "stop":
                conn.send((rid, True, None))
                return
            else:
                raise ValueError(f"unknown request {op!r}")
            conn.send((rid, True, out))
        except Exception as e:  # raised again in the lab that asked; the worker serves on
            try:
                conn.send((rid, False, e))
            except Exception:  # an exception that does not pickle: its words
                conn.send((rid, False, RuntimeError(f"{type(e).__name__}: {e}")))


# --- The server side ---------------------------------------------------------------------------

class _Worker:
    """One worker process and its pipe. Requests from many threads are queued in the pipe at once
    (each tagged, the answers matched by a reader thread): the worker never waits for the server
    to send its next request while another lab's is ready."""

    def __init__(self, ctx) -> None:
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child,), daemon=True, name="lab-worker")
        self.proc.start()
        child.close()
        self.labs = 0
        self._send_lock = threading.Lock()
        self._pending: dict[int, concurrent.futures.Future] = {}
        self._ids = itertools.count()
        self._reader = threading.Thread(target=self._read, daemon=True, name="lab-worker-reader")
        self._reader.start()

    def _read(self) -> None:
        while True:
            try:
                rid, ok, value = self.conn.recv()
            except (EOFError, OSError):
                break
            fut = self._pending.pop(rid, None)
            if fut is not None:
                fut.set_result((ok, value))
        with self._send_lock:
            pending, self._pending = self._pending, {}
        for fut in pending.values():
            fut.set_result((False, RuntimeError("the lab's worker process stopped")))

    def alive(self) -> bool:
        return self._reader.is_alive() and self.proc.is_alive()

    def call(self, op: str, lab_id: int, *args):
        fut: concurrent.futures.Future = concurrent.futures.Future()
        with self._send_lock:
            if not self._reader.is_alive():
                raise RuntimeError("the lab's worker process stopped")
            rid = next(self._ids)
            self._pending[rid] = fut
            self.conn.send((rid, op, lab_id, *args))
        ok, value = fut.result()  # waiting releases the interpreter lock
        if not ok:
            raise value if isinstance(value, BaseException) else RuntimeError(f"lab worker process: {value}")
        return value


class WorkerPool:
    """Worker processes for the labs' servo periods (started by :meth:`start` or at the first lab).

    Args:
        workers: processes, ≥ 1 (by default one per core, at most 4).
    """

    def __init__(self, workers: int | None = None) -> None:
        n = min(os.cpu_count() or 1, 4) if workers is None else int(workers)
        if n < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.n_workers = n
        self._workers: list[_Worker] = []
        self._lock = threading.Lock()
        self._ids = itertools.count()
        self._closed = False
        self.replaced = 0  # processes started again after one stopped
        self._successors: dict[_Worker, _Worker] = {}

    def _start(self) -> None:
        # spawn: the server's threads (Viser, the loop) must not be forked mid-flight.
        ctx = multiprocessing.get_context("spawn")
        self._workers = [_Worker(ctx) for _ in range(self.n_workers)]

    def start(self) -> "WorkerPool":
        """Start the processes now (they import their modules meanwhile); else at the first lab."""
        with self._lock:
            if not self._workers and not self._closed:
                self._start()
        return self

    def ping(self) -> None:
        """Wait until every worker answers (started and ready)."""
        self.start()
        for w in list(self._workers):
            w.call("ping", -1)

    def lab(self) -> "LabWorker":
        """A handle for one more lab, on the worker with the fewest labs."""
        with self._lock:
            if self._closed:
                raise RuntimeError("the lab worker processes are shut down")
            if not self._workers:
                self._start()
            w = min(self._workers, key=lambda w: w.labs)
            w.labs += 1
            return LabWorker(self, w, next(self._ids))

    def _replace(self, dead: _Worker) -> _Worker:
        """A running process in place of one that stopped (once, whichever lab notices first)."""
        with self._lock:
            if self._closed:
                raise RuntimeError("the lab worker processes are shut down")
            if dead not in self._successors:
                fresh = _Worker(multiprocessing.get_context("spawn"))
                fresh.labs = dead.labs
                self._workers[self._workers.index(dead)] = fresh
                self._successors[dead] = fresh
                self.replaced += 1
            return self._successors[dead]

    def cpu_seconds(self) -> float:
        """User + system CPU seconds of the worker processes so far (for the benchmark)."""
        total = 0.0
        tick = os.sysconf("SC_CLK_TCK")
        for w in self._workers:
            try:
                with open(f"/proc/{w.proc.pid}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
                total += (int(fields[11]) + int(fields[12])) / tick
            except (OSError, IndexError, ValueError):
                pass
        return total

    def shutdown(self) -> None:
        with self._lock:
            self._closed = True
            workers, self._workers = self._workers, []
        for w in workers:
            try:
                w.call("stop", -1)
            except Exception:
                pass
            w.proc.join(timeout=5)
            if w.proc.is_alive():
                w.proc.terminate()


class LabWorker:
    """One lab's share of a worker process: its flat images, detections, servo controller and
    display images."""

    def __init__(self, pool: WorkerPool, worker: _Worker, lab_id: int) -> None:
        self._pool, self._worker, self.lab_id = pool, worker, lab_id
        self._setup = None  # (views, render_config, detector, seed) the worker holds
        self._ids = itertools.count()

    def _call(self, op: str, *args):
        if not self._worker.alive():
            # Its process stopped (killed, crashed): this lab moves to a new one, set up again
            # as it was; a servo controller lost with the old one is an error in this lab only
            # ("press Start servo again"), a lost capture is drawn again.
            self._worker = self._pool._replace(self._worker)
            if self._setup is not None and op != "setup":
                self._worker.call("setup", self.lab_id, *self._setup)
        return self._worker.call(op, self.lab_id, *args)

    def _ensure_setup(self, views, render_config, detector, seed: int) -> None:
        # The views are rebuilt on Reset; the configurations are changed in place (View options):
        # copies are compared by value.
        old = self._setup
        if (old is None or old[0] is not views or old[1] != render_config or old[2] != detector
                or old[3] != int(seed)):
            self._call("setup", views, render_config, detector, int(seed))
            self._setup = (views, copy.copy(render_config), copy.copy(detector), int(seed))

    def capture(self, views, render_config, detector, seed: int, markers_world: np.ndarray,
                arm_points: np.ndarray, jitter_px: float, windows: np.ndarray,
                step_q: np.ndarray | None = None, step_times: tuple = ()) -> tuple[np.ndarray, "RemoteImages", object]:
        """Render both views (markers (M, 3), arm polyline (K, 3); or per camera (2, S, M, 3) and
        (2, S, K, 3): S sub-frames averaged, a motion-blurred exposure) and detect the markers in
        search windows centred on ``windows`` (2, M, 2): detections (2, M, 2), the images,
        which stay in the worker, and, when ``step_q`` (n,) is given, this lab's servo
        controller's command for that joint reading and these detections (one round trip for a
        servo period, not two; ``step_times``: ``(t, t_image)`` passed on to its step, or
        ``()``), else None."""
        self._ensure_setup(views, render_config, detector, seed)
        capture_id = next(self._ids)
        args = (capture_id, markers_world, arm_points, float(jitter_px), windows)
        cmd = None
        if step_q is None:
            det = self._call("capture", *args)
        else:
            det, cmd = self._call("capture_step", np.asarray(step_q, float), tuple(step_times), *args)
        H, W = views[0].image_size[1], views[0].image_size[0]
        return det, RemoteImages(self, capture_id, (2, H, W), (markers_world, arm_points, float(jitter_px))), cmd

    def display(self, images: "RemoteImages", overlays, scale: float, rois,
                texture: bool) -> tuple[list[Encoded], list[Encoded] | None]:
        """The display images of a capture with ``overlays`` (one per camera), JPEG-encoded, and
        their half-size frustum textures when ``texture``."""
        args = (images.capture_id, overlays, float(scale), rois, bool(texture))
        out = self._call("display", *args)
        if out is None:  # no longer kept in the worker: drawn again (same points, new noise)
            self._call("render", images.capture_id, *images.inputs)
            out = self._call("display", *args)
        return out

    def images(self, images: "RemoteImages") -> np.ndarray:
        """(2, H, W) uint8 measurement images of a capture, copied out of the worker."""
        out = self._call("images", images.capture_id)
        if out is None:
            self._call("render", images.capture_id, *images.inputs)
            out = self._call("images", images.capture_id)
        return out

    def controller(self, controller):
        """Move a servo controller (anything with ``step(q, left, right)``) into this lab's
        worker: a stand-in whose ``step`` runs there. The controller itself when it cannot be
        sent (it then steps here, as before)."""
        try:
            data = pickle.dumps(controller)
        except Exception:  # e.g. a closure in a new controller: it steps in this process
            return controller
        self._call("controller", data)
        return RemoteController(self, type(controller).__name__)

    def close(self) -> None:
        with self._pool._lock:
            self._worker.labs -= 1
        try:
            self._worker.call("drop", self.lab_id)
        except Exception:  # the pool is already shut down
            pass


class RemoteImages:
    """A capture's measurement images kept in a worker: ``Frame.images`` of a lab drawn there.
    Indexing or ``np.asarray`` copies them out (once); the display path composes them there."""

    def __init__(self, worker: LabWorker, capture_id: int, shape: tuple[int, int, int], inputs) -> None:
        self.worker, self.capture_id, self.shape, self.inputs = worker, capture_id, shape, inputs
        self._local: np.ndarray | None = None

    def local(self) -> np.ndarray:
        if self._local is None:
            self._local = self.worker.images(self)
        return self._local

    def __getitem__(self, key):
        return self.local()[key]

    def __array__(self, dtype=None, copy=None):
        a = self.local()
        return a if dtype is None else a.astype(dtype)

    def __len__(self) -> int:
        return self.shape[0]


class RemoteController:
    """A lab's servo controller running in its worker: ``step`` as the controller's own."""

    def __init__(self, worker: LabWorker, kind: str) -> None:
        self.worker, self.kind = worker, kind

    def step(self, q: np.ndarray, left: np.ndarray, right: np.ndarray, t: float | None = None,
             t_image: float | None = None):
        """The controller's step there; ``t``, ``t_image`` (the reading's and the images' times)
        only for a controller that takes them (`projkin.servo.Servo`), else left out."""
        times = () if t is None and t_image is None else (t, t_image)
        return self.worker._call("step", np.asarray(q, float), np.asarray(left, float),
                                 np.asarray(right, float), *times)
