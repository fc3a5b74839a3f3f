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
