"""The lab server's side of the trust boundary (:mod:`app.access`): the checks wired in front of
Viser when the server starts, and what the server does with their verdicts — who may drive,
telling a watcher it watches, refusing an upload. A mix-in of :class:`app.server.LabServer`,
kept apart so that the server module holds the labs and their loop."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

from app import viser_compat
from app.access import AccessPolicy, MessageGuard
from app.gui.wiring import ClientEvent
from app.lab.transfer import MAX_UPLOAD_BYTES

if TYPE_CHECKING:
    import viser

#: A watcher told it is read-only at most this often (seconds): its every message is dropped.
READ_ONLY_NOTICE_S = 3.0


class AccessMixin:
    """Who may open the lab and drive it (:class:`app.server.LabServer` provides the state)."""

    server: viser.ViserServer
    presenter: bool
    presenter_id: int | None
    _shared: Any  # the presenter mode's one LabSession

    @property
    def url(self) -> str:  # LabServer's
        raise NotImplementedError

    def session_of(self, client_id: int) -> Any:  # LabServer's
        raise NotImplementedError

    def _guard_connections(self, policy: AccessPolicy, handshake_timeout_s: float) -> None:
        """Put the checks in front of Viser (viser_compat.guard_connections)."""
        self.access = policy
        self.guard = MessageGuard(
            self._may_drive,
            self._tell_read_only,
            max_upload_bytes=MAX_UPLOAD_BYTES,
            on_upload_refused=self._upload_refused,
        )
        self._told_read_only: dict[int, float] = {}
        self.refused_connections = 0  # websockets refused at opening (origin, host, token)
        viser_compat.guard_connections(
            self.server,
            refusal=self._refusal,
            admit=self.guard.admit,
            failed=lambda cid, message, e: self.guard.bad(cid, type(message).__name__, f"{type(e).__name__}: {e}"),
            handshake_timeout_s=handshake_timeout_s,
            closed=self._closed,
        )
        viser_compat.quiet_undecodable(self._log_line)

    @property
    def join_url(self) -> str:
        """The URL to open (with the access token, when there is one)."""
        return self.access.join_url(self.url)

    def _refusal(self, path: str, headers) -> str | None:
        reason = self.access.refusal(path, headers)
        if reason is not None:
            self.refused_connections += 1
        return reason

    def _may_drive(self, client_id: int) -> bool:
        """Whether a connection may change the shared GUI and scene (presenter mode: the
        presenter; else a browser that finished Viser's handshake: the shared GUI is empty)."""
        if self.presenter:
            return client_id == getattr(self, "presenter_id", None)  # None until the server is built
        return client_id in self.server.get_clients()

    def _tell_read_only(self, client_id: int) -> None:
        if not self.presenter or client_id not in self.server.get_clients():
            return
        now = time.monotonic()
        if now - self._told_read_only.get(client_id, -READ_ONLY_NOTICE_S) < READ_ONLY_NOTICE_S:
            return
        self._told_read_only[client_id] = now
        self._shared.lab.notify(client_id, "Read-only", "Presenter mode: the presenter drives this lab; you watch.")

    def _upload_refused(self, client_id: int, transfer_uuid: str, message: str) -> None:
        """An upload over the limit, or sending more than it declared: Viser's parts so far are
        dropped (counted as they arrived, never more than the limit), the browser is told."""
        client = self.server.get_clients().get(client_id)
        for api in (self.server, client):
            if api is not None:
                viser_compat.drop_upload(api.gui, transfer_uuid)
        session = self.session_of(client_id)
        if self.presenter and client_id != self.presenter_id:
            self._shared.lab.notify(client_id, "Upload refused", message)  # a watcher: its own notice only
        elif session is not None and session.gui is not None:
            session.gui.refuse(ClientEvent(client_id), message)

    def _log_line(self, line: str) -> None:
        self.guard.log(line)  # looked up at each call: a test may replace the guard's log

    def _closed(self, client_id: int) -> None:
        self.guard.forget(client_id)
        self._told_read_only.pop(client_id, None)
