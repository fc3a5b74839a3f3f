"""The browser lab: a Viser server giving every browser its own lab, and the loop that runs them.

Each connected browser gets a :class:`LabSession`: its own :class:`~app.lab.Lab` (robot, rig,
trials, model, servo), 3-D scene and GUI, built on ``client.scene`` / ``client.gui`` so nothing
one browser does shows in another. A browser that reloads or drops finds its lab again within
the reconnect grace period (a token in the browser's localStorage says which lab is its own);
after that the lab is freed. Fits of all labs share one worker pool, so a class pressing Fit at
once queues ("Fit queued, 3 fits ahead") instead of thrashing the cores.

In presenter mode (``--presenter``) there is one lab on the server's shared GUI: the first
browser drives it, every other browser watches the same lab read-only (for a lecture). Read-only
is enforced before Viser sees a message (:mod:`app.access`): a watcher's messages never reach
the shared GUI, and every websocket's Origin (and, with ``--token``, its token) is checked when
it opens.

One loop owns the labs: for each with work (several at a time, on a few threads) it carries out
the commands the GUI callbacks queued, advances the current phase (a trial position, a poll of
the fit, servo periods due at the plant's rate), and, only when something changed, makes the
display images and sends one batched scene + GUI update (``atomic()``). The pixel work and the
servo controller's step run in worker processes (:mod:`app.lab_worker`), off this process's
interpreter lock. An idle lab costs nothing but a version check.
"""

from __future__ import annotations

import concurrent.futures
import functools
import threading
import time
import traceback
import uuid
from dataclasses import dataclass, replace

import viser

from app import viser_compat
from app.access import AccessPolicy
from app.fit_pool import FitPool
from app.gui import LabGui
from app.lab import Lab
from app.lab_state import LabSettings, Phase
from app.lab_worker import WorkerPool
from app.scene import LabScene
from app.server_access import AccessMixin

#: Frustum textures are refreshed at most this often while a lab is busy (seconds).
FRUSTUM_TEXTURE_PERIOD_S = 0.5
#: localStorage key of the browser's lab token (which lab is this browser's on reconnect).
TOKEN_KEY = "projkin-lab-token"
#: Phases in which a lab whose browser left keeps running (so a fit or a servo run finishes).
_BUSY = {Phase.TRIALS, Phase.FITTING, Phase.SERVOING}


@dataclass
class LabSession:
    """One lab and the browser that shows it.

    Attributes:
        lab: the lab (state machine, simulator, pipeline).
        scene, gui: its 3-D scene and GUI on ``api`` (None while no browser shows it).
        api: the browser's ``ClientHandle``, or the ``ViserServer`` in presenter mode.
        client_id: the browser's Viser client id (None in presenter mode).
        token: the lab's id, kept in the browser's localStorage for reconnects.
        left_at: ``time.monotonic()`` when its browser left, None while connected.
        version: the lab state version last sent.
        updates: scene + image updates sent.
    """

    lab: Lab
    scene: LabScene | None
    gui: LabGui | None
    api: viser.ClientHandle | viser.ViserServer | None
    client_id: int | None
    token: str
    left_at: float | None = None
    version: int = -1
    updates: int = 0
    texture_t: float = 0.0  # when the frustum textures were last sent


class LabServer(AccessMixin):
    """The lab served at ``http://host:port``.

    Args:
        host, port: where to listen (127.0.0.1 by default: pass ``--host 0.0.0.0`` to share).
        settings: initial settings of every new lab.
        animate: in-between frames drawn between trial positions.
        rate_hz: loop rate (display updates per second at most, per lab).
        verbose: let Viser print its banner.
        max_labs: labs at most (connected and in their reconnect grace period); a browser beyond
            that is told the lab is full.
        presenter: one lab for everyone: the first browser drives, the others watch.
        grace_s: how long a lab whose browser left is kept for a reconnect.
        fit_workers: fits running at the same time (the shared pool; the rest queue, the labs
            taking turns, each lab running one at a time: with two, one lab's long fit never
            holds another lab's).
        fit_processes: fits in worker processes (time and memory limits, killed when cancelled;
            :mod:`app.fit_pool`); False: on threads.
        loop_workers: labs stepped at the same time within one loop iteration (while one waits
            for its worker process, the others run).
        worker_processes: processes that draw the labs' flat images, detect their markers, step
            their servo controllers and encode their display images, off this process's
            interpreter lock (:mod:`app.lab_worker`; None: one per core; 0: all in this process).
        token: access token a websocket must carry (:attr:`join_url`); None: none needed.
        allowed_origins: websocket origins allowed besides the served host ("*": any).
        handshake_timeout_s: a connection that has not registered as a browser (its camera) and
            answered the lab's localStorage request by then is closed: it holds no lab.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8080,
        settings: LabSettings | None = None,
        *,
        animate: int = 3,
        rate_hz: float = 25.0,
        verbose: bool = True,
        max_labs: int = 32,
        presenter: bool = False,
        grace_s: float = 120.0,
        fit_workers: int = 2,
        loop_workers: int = 8,
        renderer: str | None = None,
        worker_processes: int | None = None,
        token: str | None = None,
        allowed_origins: frozenset[str] = frozenset(),
        handshake_timeout_s: float = 10.0,
        fit_processes: bool = True,
    ) -> None:
        if int(max_labs) < 1:
            raise ValueError(f"max_labs must be >= 1, got {max_labs}")
        if not grace_s >= 0:
            raise ValueError(f"grace_s must be >= 0, got {grace_s}")
        self.settings = (settings or LabSettings()).check()
        self.renderer = renderer
        self.animate = int(animate)
        self.rate_hz = float(rate_hz)
        self.max_labs = int(max_labs)
        self.presenter = bool(presenter)
        self.grace_s = float(grace_s)
        # Fits in worker processes, with time and memory limits; the labs take turns in its queue.
        self.pool = FitPool(fit_workers, processes=fit_processes)
        # Started now: they import their modules while the first browser connects.
        self.workers = None if worker_processes == 0 else WorkerPool(worker_processes).start()
        self.handshake_timeout_s = float(handshake_timeout_s)
        # Labs are built here, a few at a time, not on Viser's pool (which runs the GUI callbacks).
        self._connector = concurrent.futures.ThreadPoolExecutor(max_workers=4, thread_name_prefix="lab-connect")
        self._steppers = concurrent.futures.ThreadPoolExecutor(
            max_workers=max(1, int(loop_workers)), thread_name_prefix="lab-step"
        )
        self.server = viser.ViserServer(host=host, port=port, label="projkin lab", verbose=verbose)
        self._guard_connections(AccessPolicy(host, token, frozenset(allowed_origins)), handshake_timeout_s)
        self._lock = threading.RLock()
        self._sessions: dict[str, LabSession] = {}
        self._by_client: dict[int, LabSession] = {}
        self.presenter_id: int | None = None
        self._presenter_token: str | None = None
        self._presenter_left: float | None = None
        self._stop = threading.Event()
        self._wake = threading.Event()  # the loop's sleep ends early: a step ended, or stop()
        self._in_flight: dict[str, concurrent.futures.Future] = {}  # labs being stepped (run()), by token
        self._thread: threading.Thread | None = None
        self.loop_error: BaseException | None = None
        self.refused_clients = 0  # browsers turned away because the lab was full
        if self.presenter:
            self.server.gui.configure_theme(dark_mode=False, control_width="large", show_logo=False)
            lab = self._new_lab()
            scene = LabScene(self.server, lab)
            gui = LabGui(self.server, lab, scene, may_drive=lambda cid: cid == self.presenter_id)
            self._shared = LabSession(lab, scene, gui, self.server, None, "presenter")
            self._sessions["presenter"] = self._shared
            self._send_update(self._shared)
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)

    @property
    def port(self) -> int:
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        host = self.server.get_host()
        host = "127.0.0.1" if host in ("0.0.0.0", "") else host
        return f"http://{host}:{self.port}"

    # --- Sessions ----------------------------------------------------------------------------

    def sessions(self) -> list[LabSession]:
        """All labs (connected ones and those in their reconnect grace period)."""
        with self._lock:
            return list(self._sessions.values())

    def session_of(self, client_id: int) -> LabSession | None:
        """The lab a browser sees (in presenter mode: the one lab)."""
        with self._lock:
            if self.presenter:
                return self._shared
            return self._by_client.get(int(client_id))

    @property
    def lab(self) -> Lab:
        """The lab, when there is exactly one (presenter mode, or one browser): tests, benchmarks."""
        return self._only().lab

    @property
    def gui(self) -> LabGui:
        gui = self._only().gui
        assert gui is not None  # _only's lab is shown
        return gui

    @property
    def scene(self) -> LabScene:
        scene = self._only().scene
        assert scene is not None  # _only's lab is shown
        return scene

    def _only(self) -> LabSession:
        with self._lock:
            live = [s for s in self._sessions.values() if s.gui is not None]
        if len(live) != 1:
            raise RuntimeError(f"{len(live)} labs are shown: ask session_of(client_id)")
        return live[0]

    def _new_lab(self) -> Lab:
        lab = Lab(
            replace(self.settings),
            animate=self.animate,
            pool=self.pool.for_owner(object()),  # its own turn in the fit queue
            paced=True,
            renderer=self.renderer,
        )
        if self.workers is not None:
            lab.worker = self.workers.lab()
        return lab

    def _on_connect(self, client: viser.ClientHandle) -> None:
        # The browser's lab token first, without holding a thread while it answers (Viser's pool
        # runs every lab's GUI callbacks); a connection that never answers gets no lab.
        def answered(token: str | None, ok: bool) -> None:
            if not ok:
                viser_compat.close_connection(self.server, client.client_id, "no answer to the lab's handshake")
                return
            self._connector.submit(self._connect_with_token, client, token).add_done_callback(_print_error)

        viser_compat.read_local_storage(client, TOKEN_KEY, self.handshake_timeout_s, answered)

    def _connect_with_token(self, client: viser.ClientHandle, token: str | None) -> None:
        # On the connect threads: building a lab's scene and GUI never stalls the loop.
        if self.presenter:
            self._connect_presenter(client, token)
            shared = self._shared.gui
            if shared is not None:
                shared.watch_viewport(client)  # frames its view, now and on resize
            return
        full = False
        with self._lock:
            old = self._sessions.get(token) if token else None
            if old is not None and old.left_at is None:
                old = None  # the same token open in a second tab: that tab gets a lab of its own
            if old is None:
                self._free_expired(time.monotonic())
                if len(self._sessions) >= self.max_labs:
                    self._evict_oldest_detached()
                if len(self._sessions) >= self.max_labs:
                    self.refused_clients += 1
                    full = True
                else:
                    token = uuid.uuid4().hex
                    # Reserve the place now: other browsers connecting meanwhile count it.
                    self._sessions[token] = LabSession(None, None, None, client, client.client_id, token)  # type: ignore[arg-type]
            else:
                old.left_at = None  # not freed while we rebuild its GUI
        if full:
            client.gui.configure_theme(dark_mode=False, show_logo=False)
            msg = (
                f"**The lab is full**: {self.max_labs} labs are in use on this server "
                f"(`--max-labs {self.max_labs}`). Try again in a few minutes, or ask for a larger limit."
            )
            client.gui.add_markdown(msg)
            client.add_notification(
                "Lab full", msg.replace("**", "").replace("`", ""), color="red", auto_close_seconds=None
            )
            return
        assert token is not None  # the reconnecting lab's, or a new one
        try:
            client.gui.configure_theme(dark_mode=False, control_width="large", show_logo=False)
            lab = old.lab if old is not None else self._new_lab()
            with lab.state.lock:  # the loop does not tick a lab without GUI; commands wait meanwhile
                scene = LabScene(client, lab)
                gui = LabGui(client, lab, scene)
        except Exception:
            with self._lock:  # give the place back
                if old is None:
                    self._sessions.pop(token, None)
                else:
                    old.left_at = time.monotonic()
            raise
        session = LabSession(lab, scene, gui, client, client.client_id, token)
        with self._lock:
            if client.client_id not in self.server.get_clients():  # left while we built it
                session.left_at = time.monotonic()
                session.scene = session.gui = None
                session.api = None
            else:
                self._by_client[client.client_id] = session
            self._sessions[token] = session
        try:
            client.local_storage.set_item(TOKEN_KEY, token)
        except Exception:  # a browser without localStorage: no reconnect, the lab still works
            pass
        if old is not None:
            client.add_notification("Welcome back", "Your lab is as you left it.", auto_close_seconds=4.0)

    def _connect_presenter(self, client: viser.ClientHandle, token: str | None) -> None:
        with self._lock:
            if self.presenter_id is None and (self._presenter_token is None or token == self._presenter_token):
                self.presenter_id = client.client_id
                self._presenter_left = None
                if self._presenter_token is None:
                    self._presenter_token = uuid.uuid4().hex
                mine = True
            else:
                mine = False
        if mine:
            assert self._presenter_token is not None  # set above
            client.local_storage.set_item(TOKEN_KEY, self._presenter_token)
            client.add_notification(
                "Presenter", "You drive this lab; everyone else watches it.", auto_close_seconds=6.0
            )
        else:
            client.add_notification(
                "Watching", "Presenter mode: you watch the presenter's lab (read-only).", auto_close_seconds=6.0
            )

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        now = time.monotonic()
        with self._lock:
            if self.presenter:
                if client.client_id == self.presenter_id:
                    self.presenter_id = None
                    self._presenter_left = now
                return
            session = self._by_client.pop(client.client_id, None)
            if session is not None:
                session.left_at = now
                session.api = None
                session.gui = None  # its widgets died with the connection
                session.scene = None

    def _free_expired(self, now: float) -> None:
        """Free labs whose browser left more than the grace period ago (lock held)."""
        for token, s in list(self._sessions.items()):
            if (
                s.lab is not None
                and s.left_at is not None
                and now - s.left_at > self.grace_s
                and token not in self._in_flight
            ):
                del self._sessions[token]
                s.lab.close()

    def _evict_oldest_detached(self) -> None:
        """Make room for a new browser: free the lab that has waited longest for its own."""
        detached = [
            s
            for s in self._sessions.values()
            if s.lab is not None and s.left_at is not None and s.token not in self._in_flight
        ]
        if detached:
            s = min(detached, key=lambda s: s.left_at if s.left_at is not None else 0.0)  # all have left
            del self._sessions[s.token]
            s.lab.close()

    def _presenter_handover(self, now: float) -> None:
        """The presenter left and did not return within the grace period: the longest-connected
        browser drives."""
        if self._presenter_left is None or now - self._presenter_left <= self.grace_s:
            return
        clients = self.server.get_clients()
        self._presenter_token = None
        self._presenter_left = None
        if clients:
            cid = min(clients)
            self.presenter_id = cid
            self._presenter_token = uuid.uuid4().hex
            clients[cid].local_storage.set_item(TOKEN_KEY, self._presenter_token)
            clients[cid].add_notification(
                "Presenter", "The presenter left: you drive this lab now.", auto_close_seconds=6.0
            )

    # --- The loop ----------------------------------------------------------------------------

    def step(self) -> int:
        """One loop iteration over every lab; returns how many updates were sent."""
        now = time.perf_counter()
        # Idle labs cost a version check; only labs with something to do go to the workers.
        busy = [s for s in self._housekeep() if self._has_work(s, now)]
        if len(busy) <= 1:
            return sum(self._safe_step(s, now) for s in busy)
        return sum(self._steppers.map(lambda s: self._safe_step(s, now), busy))

    def _housekeep(self) -> list[LabSession]:
        """Free expired labs, hand the presenter's lab over if due; the labs to consider."""
        with self._lock:
            self._free_expired(time.monotonic())
            if self.presenter:
                self._presenter_handover(time.monotonic())
            return [s for s in self._sessions.values() if s.lab is not None]

    @staticmethod
    def _has_work(s: LabSession, now: float) -> bool:
        lab = s.lab
        ph = lab.state.phase
        # A paced servo between two periods has nothing to do (costs a clock check).
        return (
            bool(lab.state.commands)
            or ph in (Phase.TRIALS, Phase.FITTING)
            or lab.servo_due(now)
            or lab.uploading
            or lab.state.version != s.version
            or lab.has_pending_output
        )

    def _safe_step(self, s: LabSession, now: float) -> int:
        try:
            return self._step_session(s, now)
        except Exception as e:  # one lab's failure is reported in that lab only
            self.loop_error = e
            st = s.lab.state
            st.status = f"Error: {e}"
            st.phase = Phase.IDLE if st.model is None else Phase.FITTED
            st.version += 1
            traceback.print_exc()
            return 0

    def _step_session(self, s: LabSession, now: float) -> int:
        lab, gui, scene, api = s.lab, s.gui, s.scene, s.api  # the connect threads may clear them
        # its browser left (or is being rebuilt): finish busy work, draw nothing
        if gui is None or scene is None or api is None:
            if lab.state.phase in _BUSY and not lab.state.lock.locked():
                lab.tick(now)
            return 0
        if lab.state.lock.locked():
            return 0  # its GUI is being (re)built on the connect thread
        lab.tick(now)
        sent = 0
        if lab.state.version != s.version:
            self._send_update(s, gui, scene, api)
            sent = 1
        self._deliver(s)
        return sent

    def _send_update(self, s: LabSession, gui=None, scene=None, api=None) -> None:
        gui, scene, api = gui or s.gui, scene or s.scene, api or s.api
        s.version = s.lab.state.version
        # Frustum textures: the same pictures, smaller (they are a few centimetres in the scene),
        # at most twice a second while busy: encoding them at every servo period costs more than
        # anyone sees. Once the lab is idle again the last picture always goes out.
        now = time.perf_counter()
        texture = s.lab.state.phase not in _BUSY or now - s.texture_t >= FRUSTUM_TEXTURE_PERIOD_S
        if texture:
            s.texture_t = now
        # Flat images live in the lab's worker process: composed and encoded there (app.lab_worker).
        encoded = gui.render_encoded(texture)
        if encoded is not None:
            images, small = encoded
        else:
            images = gui.render_images()
            small = [img[::2, ::2] for img in images] if texture else None
        extra = gui.extra_images()  # Setup ▸ Third camera: drawn here
        images = [*images, *extra]
        if small is not None:
            small = [*small, *(img[::2, ::2] for img in extra)]
        with api.atomic():
            scene.update(small)
            gui.update(images)
        s.updates += 1

    def _deliver(self, s: LabSession) -> None:
        lab = s.lab
        downloads, notices = lab.pop_downloads(), lab.pop_notices()
        if not downloads and not notices:
            return
        if self.presenter:
            clients = self.server.get_clients()
            for client_id, name, content in downloads:
                target = clients.get(client_id) if client_id is not None else None
                (target or self.server).send_file_download(name, content, save_immediately=True)
            for client_id, title, body in notices:
                targets = [clients[client_id]] if client_id in clients else list(clients.values())
                for client in targets:
                    client.add_notification(title, body, auto_close_seconds=8.0, color="red")
            return
        api = s.api
        if api is None:
            return  # its browser left: nothing to deliver to
        for _client_id, name, content in downloads:
            api.send_file_download(name, content, save_immediately=True)
        for _client_id, title, body in notices:
            api.add_notification(title, body, auto_close_seconds=8.0, color="red")

    @property
    def updates(self) -> int:
        """Scene + image updates sent, all labs (for the benchmark)."""
        return sum(s.updates for s in self.sessions())

    def run(self) -> None:
        """Run the loop until :meth:`stop` (or Ctrl-C).

        Unlike :meth:`step`, a lab's step does not wait for the other labs' steps: each busy lab
        is handed to the stepping threads when it has work and is not already being stepped, and
        the loop wakes at the next paced servo period (or when a step ends), not a whole loop
        period later, so that ten labs servoing at 1× each get their 10 periods a second instead
        of losing the time the slowest lab of a round takes."""
        period = 1.0 / self.rate_hz
        try:
            while not self._stop.is_set():
                t0 = time.perf_counter()
                self._wake.clear()
                due = self._dispatch(t0)
                self._wake.wait(max(0.0, min(t0 + period, due) - time.perf_counter()))
        except KeyboardInterrupt:
            pass

    def _dispatch(self, now: float) -> float:
        """Hand every lab with work that is not being stepped to the stepping threads; returns
        the earliest next paced servo period of the others (``inf`` if none)."""
        due = float("inf")
        for s in self._housekeep():
            if s.token in self._in_flight:
                continue
            if self._has_work(s, now):
                self._in_flight[s.token] = fut = self._steppers.submit(self._safe_step, s, now)
                fut.add_done_callback(functools.partial(self._stepped, s.token))
            else:
                t = s.lab.next_servo_time()
                if t is not None:
                    due = min(due, t)
        return due

    def _stepped(self, token: str, fut: concurrent.futures.Future) -> None:
        self._in_flight.pop(token, None)
        if not fut.cancelled() and fut.exception() is None and fut.result():
            self._wake.set()  # it sent an update: its next period may be due already

    def start(self) -> LabServer:
        """Run the loop in a background thread (tests, benchmarks)."""
        self._thread = threading.Thread(target=self.run, name="lab-loop", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
        # Steps still running finish before their labs close (each is one servo period at most).
        concurrent.futures.wait(list(self._in_flight.values()), timeout=10.0)
        for s in self.sessions():
            if s.lab is not None:
                s.lab.close()
        self.pool.shutdown()
        self._steppers.shutdown(wait=False, cancel_futures=True)
        self._connector.shutdown(wait=False, cancel_futures=True)
        if self.workers is not None:
            self.workers.shutdown()
        self.server.stop()


def _print_error(fut: concurrent.futures.Future) -> None:
    """A connect thread's failure goes to stderr (the executor would keep it silently)."""
    e = None if fut.cancelled() else fut.exception()
    if e is not None:
        traceback.print_exception(e)
