"""A scripted browser for the lab's loopback tests and benchmarks: a websocket client that
registers with Viser as a browser does (it reports its camera), reads everything the server
sends (a browser that does not keep up is dropped), answers localStorage requests like a
browser (so a lab can be found again on reconnect), and can send GUI values as a browser would
— including values no widget would allow."""

from __future__ import annotations

import socket
import threading
import time

import msgspec.msgpack
import viser
import zstandard
from viser import _messages
from websockets.sync.client import connect


class FakeBrowser:
    """Args:
        port: the lab server's port.
        storage: this browser's localStorage (shared between "tabs" of one browser); None
            answers every localStorage request "blocked" (a browser whose storage is off).
        answers: answer localStorage requests at all (False: a client that never does).
        path: the websocket's path and query ("/TOKEN", "/?token=TOKEN").
        origin: the Origin header (a browser's page: "http://127.0.0.1:PORT"); None sends none.
        host: the host name in the URL (and the Host header); the socket still goes to 127.0.0.1.
        hello: register as a browser (report the camera); False stays silent (Viser's handshake
            never finishes).
    """

    def __init__(self, port: int, storage: dict | None = None, *, path: str = "", origin: str | None = None,
                 host: str = "127.0.0.1", hello: bool = True, answers: bool = True) -> None:
        self.storage = storage
        self.answers = answers
        self.bytes = 0
        self.frames = 0
        self._stop = threading.Event()
        self._zstd = zstandard.ZstdDecompressor()
        sock = socket.create_connection(("127.0.0.1", port), timeout=10)
        self.ws = connect(f"ws://{host}:{port}{path}", sock=sock, origin=origin,  # type: ignore[arg-type]
                          subprotocols=[f"viser-v{viser.__version__}"], max_size=None, open_timeout=10)
        if hello:
            self.send(_messages.ViewerCameraMessage(
                wxyz=(1.0, 0.0, 0.0, 0.0), position=(3.0, 0.0, 1.0), fov=1.0, near=0.01, far=100.0,
                image_height=800, image_width=1280, look_at=(0.0, 0.0, 0.5), up_direction=(0.0, 0.0, 1.0)))
        self._decode_until = time.monotonic() + 15.0  # localStorage requests come at connect
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def send(self, message: _messages.Message) -> None:
        self.ws.send(msgspec.msgpack.encode(message.as_serializable_dict()))

    def set_value(self, handle, value) -> None:
        """What a browser sends when a widget changes: any value, checked or not."""
        self.send(_messages.GuiUpdateMessage(handle._impl.uuid, {"value": value}))

    def click(self, handle) -> None:
        self.set_value(handle, True)

    def forge(self, handle, **updates) -> None:
        """A GUI update no page sends: any attributes of the widget (``update_cb=[]``, ``props=1``)."""
        self.send(_messages.GuiUpdateMessage(handle._impl.uuid, updates))

    @property
    def closed(self) -> bool:
        """Whether the server closed this connection."""
        from websockets.protocol import State

        return self.ws.protocol.state is State.CLOSED or not self.thread.is_alive()

    @property
    def close_reason(self) -> str | None:
        rcvd = self.ws.protocol.close_rcvd
        return None if rcvd is None else rcvd.reason

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                raw = self.ws.recv(timeout=0.1)
            except TimeoutError:
                continue
            except Exception:
                return
            self.bytes += len(raw)
            self.frames += 1
            if self.answers and time.monotonic() < self._decode_until:
                self._answer_storage(raw)

    def _answer_storage(self, raw: bytes) -> None:
        n_inner = int.from_bytes(raw[:8], "little")
        n_comp = int.from_bytes(raw[8:16], "little")
        inner = self._zstd.decompress(raw[16:16 + n_comp], max_output_size=n_inner)
        for m in msgspec.msgpack.decode(inner).get("messages", ()):
            kind = m.get("type")
            if kind == "LocalStorageSetItemMessage" and self.storage is not None:
                self.storage[m["key"]] = m["value"]
            elif kind == "LocalStorageGetItemRequestMessage":  # without storage: "blocked", as a browser says
                self.send(_messages.LocalStorageGetItemResponseMessage(
                    value=None if self.storage is None else self.storage.get(m["key"]),
                    error="localStorage is blocked" if self.storage is None else None,
                    request_uuid=m["request_uuid"]))

    def close(self) -> None:
        self._stop.set()
        self.thread.join(timeout=2)
        self.ws.close()


def upload(browser: FakeBrowser, handle, name: str, data: bytes, part_bytes: int = 2**20) -> None:
    """Send a file through an upload button as a browser does (start message, then parts)."""
    import uuid

    parts = [data[i:i + part_bytes] for i in range(0, len(data), part_bytes)]
    tid = uuid.uuid4().hex
    browser.send(_messages.FileTransferStartUpload(
        source_component_uuid=handle._impl.uuid, transfer_uuid=tid, filename=name,
        mime_type="application/json", part_count=len(parts), size_bytes=len(data)))
    for i, p in enumerate(parts):
        browser.send(_messages.FileTransferPart(source_component_uuid=handle._impl.uuid,
                                                transfer_uuid=tid, part_index=i, content=p))
