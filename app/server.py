"""The browser lab: a Viser server, the lab's GUI and scene, and the loop that runs it all.

One loop thread owns the lab: it carries out the commands the GUI callbacks queued, advances
the current phase by one step (a trial position, a poll of the fit running in its worker
thread, or one servo iteration), renders the camera images and sends one batched scene + GUI
update (``server.atomic()``). Viser's event loop only ever relays messages, so neither a fit
nor a slow browser can stall it.
"""

from __future__ import annotations

import threading
import time

import viser

from app.gui import LabGui
from app.lab import Lab
from app.lab_state import LabSettings, Phase
from app.scene import LabScene, default_camera_pose

#: Phases that change the picture at every step, even when no command arrived. (Not FITTING:
#: the fit's progress bumps the state's version, and rendering meanwhile would only slow it.)
_ACTIVE = {Phase.TRIALS, Phase.SERVOING}


class LabServer:
    """The lab served at ``http://host:port``.

    Args:
        host, port: where to listen (127.0.0.1 by default: pass ``--host 0.0.0.0`` to share).
        settings: initial lab settings.
        animate: in-between frames drawn between trial positions.
        rate_hz: loop rate; each servo iteration is one loop step (dt of simulated time).
        verbose: let Viser print its banner.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8080, settings: LabSettings | None = None,
                 *, animate: int = 3, rate_hz: float = 25.0, verbose: bool = True) -> None:
        self.server = viser.ViserServer(host=host, port=port, label="projkin lab", verbose=verbose)
        self.lab = Lab(settings, animate=animate)
        self.scene = LabScene(self.server, self.lab)
        self.gui = LabGui(self.server, self.lab, self.scene)
        self.rate_hz = float(rate_hz)
        self.updates = 0  # scene + image updates sent (for the benchmark)
        self._version = -1
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.loop_error: BaseException | None = None
        self.server.on_client_connect(self._on_connect)
        self._send_update()

    @property
    def port(self) -> int:
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        host = self.server.get_host()
        host = "127.0.0.1" if host in ("0.0.0.0", "") else host
        return f"http://{host}:{self.port}"

    def _on_connect(self, client: viser.ClientHandle) -> None:
        # Per-client view only; the lab itself is shared by every browser.
        position, look_at = default_camera_pose(self.lab)
        client.camera.up_direction = (0.0, 0.0, 1.0)
        client.camera.position = position
        client.camera.look_at = look_at

    # --- The loop ----------------------------------------------------------------------------

    def step(self) -> bool:
        """One loop iteration; returns whether an update was sent."""
        self.lab.tick()
        sent = False
        if self.lab.state.version != self._version or self.lab.state.phase in _ACTIVE:
            self._send_update()
            sent = True
        self._deliver()
        return sent

    def _send_update(self) -> None:
        self._version = self.lab.state.version
        images = self.gui.render_images()
        # Frustum textures: the same pictures, smaller (they are a few centimetres in the scene).
        small = [img[::2, ::2] for img in images]
        with self.server.atomic():
            self.scene.update(small)
            self.gui.update(images)
        self.updates += 1

    def _deliver(self) -> None:
        clients = self.server.get_clients()
        for client_id, name, content in self.lab.pop_downloads():
            target = clients.get(client_id) if client_id is not None else None
            (target or self.server).send_file_download(name, content, save_immediately=True)
        for client_id, title, body in self.lab.pop_notices():
            # Notifications are per browser: the one who clicked, or everyone for scripted clicks.
            targets = [clients[client_id]] if client_id in clients else list(clients.values())
            for client in targets:
                client.add_notification(title, body, auto_close_seconds=8.0, color="red")

    def run(self) -> None:
        """Run the loop until :meth:`stop` (or Ctrl-C)."""
        period = 1.0 / self.rate_hz
        try:
            while not self._stop.is_set():
                t0 = time.perf_counter()
                try:
                    self.step()
                except Exception as e:  # keep serving; show the error instead of dying
                    self.loop_error = e
                    self.lab.state.status = f"Error: {e}"
                    self.lab.state.phase = Phase.IDLE if self.lab.state.model is None else Phase.FITTED
                    self.lab.state.version += 1
                    import traceback

                    traceback.print_exc()
                self._stop.wait(max(0.0, period - (time.perf_counter() - t0)))
        except KeyboardInterrupt:
            pass

    def start(self) -> "LabServer":
        """Run the loop in a background thread (tests, benchmarks)."""
        self._thread = threading.Thread(target=self.run, name="lab-loop", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
        self.lab.close()
        self.server.stop()
