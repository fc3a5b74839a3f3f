"""Every use of Viser's private internals by the lab, in one place (written against viser 1.1.1).

The lab reaches past Viser's public API for speed (scene nodes posed and images sent without the
generic setters, which cost more than the messages themselves at every servo period) and for an
upload size limit that acts before a file's parts arrive. Each function here falls back to the
public API, or does nothing, when this Viser's internals differ; a Viser upgrade is checked here
and nowhere else (``tests/test_app_layout.py`` allows private names of other modules only here).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from viser import _messages

#: Viser's message classes (``viser._messages``): the tests' fake browser and the scene's own
#: messages use them.
messages = _messages


def set_transform(handle, wxyz, pos) -> None:
    """Pose a scene node: ``wxyz`` (4,) or None (position only), ``pos`` (3,) floats.

    Only the parts that changed are queued, compared on plain floats (Viser's setters compare
    with ``np.allclose`` and cast the value again). The public setters stand in when this
    Viser's handles differ.
    """
    impl: Any = getattr(handle, "_impl", None)  # Viser's private node state: duck-typed
    api = getattr(impl, "api", None)
    if api is None or not hasattr(api, "_queue_scene_message"):
        if wxyz is not None:
            handle.wxyz = wxyz
        handle.position = pos
        return
    if impl.removed:
        raise RuntimeError(f"Cannot pose the removed scene node {impl.name!r}")
    parts: tuple[tuple[Any, Any, Any], ...] = ((impl.position, pos, _messages.SetPositionMessage),)
    if wxyz is not None:
        parts = ((impl.wxyz, wxyz, _messages.SetOrientationMessage),) + parts
    for current, new, message in parts:
        values = tuple(float(v) for v in new)
        if all(abs(a - b) <= 1e-9 for a, b in zip(current.tolist(), values, strict=True)):
            continue
        current[:] = values
        api._queue_scene_message(message(impl.name, values))


def set_points(handle, points) -> None:
    """Assign a scene node's ``points`` array, queued only when it changed.

    Viser's generic setter works out each value's cast from the type hints anew; here the value
    is cast to the stored array's dtype and the update queued as that setter would (the setter
    stands in when this Viser's handles differ).
    """
    import numpy as np

    impl: Any = getattr(handle, "_impl", None)  # Viser's private node state: duck-typed
    current = getattr(getattr(impl, "props", None), "points", None)
    if not isinstance(current, np.ndarray) or not hasattr(handle, "_queue_update"):
        handle.points = points
        return
    if impl.removed:
        raise RuntimeError(f"Cannot assign to 'points' on the removed scene node {impl.name!r}")
    value = np.asarray(points).astype(current.dtype)  # a fresh array, never the caller's
    if value.shape == current.shape:
        if np.array_equal(current, value):
            return
        current[:] = value
    else:
        impl.props.points = value.copy()
    handle._queue_update("points", value)  # its own snapshot: the stored array is updated in place
    handle._on_prop_assigned("points")


def set_gui_jpeg(handle, data: bytes) -> None:
    """Show JPEG bytes encoded elsewhere (the lab's worker process) on a GUI image, as they are."""
    handle._format = "jpeg"
    handle._data = data


def set_frustum_jpeg(handle, data: bytes) -> None:
    """Show JPEG bytes encoded elsewhere on a camera frustum's image, as they are."""
    handle._format = "jpeg"
    handle._image_data = data


def on_upload_start(gui_api, upload_handle, on_start: Callable[[int, object], None]) -> bool:
    """Call ``on_start(client_id, message)`` when a browser announces an upload, before its
    parts arrive (``message``: name, ``size_bytes``, ``transfer_uuid``,
    ``source_component_uuid``); False when this Viser has no such hook (the size is still
    checked once the file is in)."""
    try:
        gui_api._websock_interface.register_handler(_messages.FileTransferStartUpload, on_start)
    except AttributeError:
        return False
    return True


def upload_uuid(upload_handle) -> str:
    """The upload button's component id (``message.source_component_uuid`` of its uploads)."""
    return upload_handle._impl.uuid


def drop_upload(gui_api, transfer_uuid) -> None:
    """Forget an announced upload: its parts are ignored as they arrive."""
    gui_api._current_file_upload_states.pop(transfer_uuid, None)


def clear_upload(upload_handle) -> None:
    """Drop the upload button's copy of the last file (the lab holds the bytes it needs)."""
    f = upload_handle.value
    upload_handle._impl.value = type(f)("", b"")


def guard_connections(
    server,
    *,
    refusal: Callable[[str, Any], str | None],
    admit: Callable[[int, object, bool], bool],
    failed: Callable[[int, object, BaseException], bool],
    handshake_timeout_s: float | None = None,
    closed: Callable[[int], None] | None = None,
) -> bool:
    """Put the lab's checks in front of Viser's handling of everything browsers send.

    - ``refusal(path, headers)`` runs when a websocket opens, before any of its messages is
      read: a reason closes it (code 1008, the reason as the close message).
    - ``admit(client_id, message, shared)`` runs before Viser's handlers of the server's shared
      GUI and scene (``shared``) and of the connection's own: False drops the message, so Viser
      never assigns any of it (it would set any attribute a client names, and sync it to
      everyone, before the lab's callbacks run).
    - ``failed(client_id, message, exc)`` when one of Viser's handlers raises on a message
      (a value no cast takes): True closes the connection.
    - a connection that has not reported its camera (Viser's handshake) within
      ``handshake_timeout_s`` is closed.

    Written against viser 1.1.1's ``infra.WebsockServer`` (``_handle_incoming_message``, called
    for the server and for each connection, and ``_live_connections``); False, and nothing
    guarded, when this Viser's internals differ.
    """
    import asyncio

    ws: Any = getattr(server, "_websock_server", None)
    if ws is None or not hasattr(ws, "_handle_incoming_message") or not hasattr(ws, "_live_connections"):
        return False

    def guarded(inner, shared: bool):
        async def handle(client_id, message) -> None:
            if not admit(int(client_id), message, shared):
                return
            try:
                await inner(client_id, message)
            except Exception as e:  # a malformed message: one log line, then closed (failed's call)
                if failed(int(client_id), message, e):
                    close_connection(server, int(client_id), "too many messages the lab refuses")

        return handle

    ws._handle_incoming_message = guarded(ws._handle_incoming_message, True)

    async def on_open(conn) -> None:
        cid = int(conn.client_id)
        websocket = ws._live_connections.get(conn.client_id)
        request = getattr(websocket, "request", None)
        path = getattr(request, "path", "/") or "/"
        headers = getattr(request, "headers", None) or {}
        reason = refusal(path, headers)
        if reason is not None and websocket is not None:
            await websocket.close(1008, reason[:120])  # before its first message is read
            return
        conn._handle_incoming_message = guarded(conn._handle_incoming_message, False)
        if handshake_timeout_s is not None:
            loop = asyncio.get_running_loop()
            loop.call_later(handshake_timeout_s, _close_if_silent, server, cid)

    async def on_close(conn) -> None:
        if closed is not None:
            closed(int(conn.client_id))

    ws.on_client_connect(on_open)
    ws.on_client_disconnect(on_close)
    return True


def _close_if_silent(server, client_id: int) -> None:
    if client_id not in server.get_clients():
        close_connection(server, client_id, "no handshake")


def close_connection(server, client_id: int, reason: str) -> None:
    """Close one browser's websocket (from any thread); nothing if it is gone."""
    import asyncio

    ws: Any = getattr(server, "_websock_server", None)
    websocket = getattr(ws, "_live_connections", {}).get(client_id)
    loop = getattr(ws, "_background_event_loop", None)
    if websocket is None or loop is None or loop.is_closed():
        return
    asyncio.run_coroutine_threadsafe(websocket.close(1008, reason[:120]), loop)


def read_local_storage(client, key: str, timeout_s: float, done: Callable[[str | None, bool], None]) -> None:
    """Ask a browser for a localStorage value without holding a thread while it answers
    (``client.local_storage.get_item`` blocks one of Viser's pool threads, which run every GUI
    callback: 200 connections that never answer stalled every lab's buttons).

    ``done(value, answered)`` is called once: with the value (None when absent or when the
    browser's storage is blocked) and True, or with (None, False) after ``timeout_s`` without an
    answer. Falls back to the blocking call on a thread of its own when this Viser differs.
    """
    import threading
    import uuid

    conn: Any = getattr(client, "_websock_connection", None)
    if conn is None or not hasattr(conn, "register_handler"):

        def blocking() -> None:
            try:
                value = client.local_storage.get_item(key, timeout=timeout_s)
            except TimeoutError:
                done(None, False)
            except Exception:  # storage blocked, or the browser left
                done(None, True)
            else:
                done(value, True)

        threading.Thread(target=blocking, daemon=True).start()
        return
    request = uuid.uuid4().hex
    lock = threading.Lock()
    finished = False

    def finish(value, answered: bool) -> None:
        nonlocal finished
        with lock:
            if finished:
                return
            finished = True
        try:
            conn.unregister_handler(_messages.LocalStorageGetItemResponseMessage, got)
        except (AssertionError, ValueError):  # already gone
            pass
        timer.cancel()
        done(value, answered)

    def got(_client_id, message) -> None:
        if message.request_uuid == request:
            finish(message.value if message.error is None else None, True)

    timer = threading.Timer(timeout_s, finish, args=(None, False))
    timer.daemon = True
    conn.register_handler(_messages.LocalStorageGetItemResponseMessage, got)
    conn.queue_message(_messages.LocalStorageGetItemRequestMessage(key=key, request_uuid=request))
    client.flush()
    timer.start()


_UNDECODABLE_LOG: list[Callable[[str], None]] = [print]


def quiet_undecodable(log: Callable[[str], None]) -> bool:
    """A connection sending bytes that are no Viser message (msgpack garbage, an unknown type):
    one ``log`` line and the connection closes, instead of the traceback Viser's connection
    handler leaves in the log for each. Wraps ``viser._messages.Message.deserialize`` (viser
    1.1.1; once per process); False when this Viser has no such method."""
    _UNDECODABLE_LOG[0] = log  # the newest server's log (one wrapper per process)
    base: Any = _messages.Message
    inner = getattr(base, "deserialize", None)
    if inner is None or getattr(inner, "_lab_quiet", False):
        return inner is not None
    from websockets.exceptions import ConnectionClosedError

    def deserialize(cls, message):
        try:
            return inner.__func__(cls, message)
        except Exception as e:
            _UNDECODABLE_LOG[0](f"lab: a connection sent bytes that are no Viser message ({type(e).__name__}); closed")
            # Viser's handler takes a closed connection quietly: this one is closed now.
            raise ConnectionClosedError(None, None) from None

    deserialize._lab_quiet = True  # type: ignore[attr-defined]
    base.deserialize = classmethod(deserialize)
    return True
