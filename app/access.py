"""Who may open the lab and what a browser's messages may do: the checks the server makes on
every websocket before Viser acts on it (docs/lab.md, "Sharing the lab").

- :class:`AccessPolicy`: a websocket is refused when its ``Origin`` is not the host it was served
  from (a web page elsewhere, open in a student's browser, cannot drive the lab), when a lab
  bound to the loopback interface is reached under another host name (DNS rebinding), and, with
  an access token, when the websocket's path or query does not carry the token.
- :class:`MessageGuard`: a message reaches Viser only from a connection allowed to drive (in
  presenter mode, the presenter's alone: the lessons, sliders, view options and buttons are all
  on the one shared GUI), and a GUI update only ever sets a widget's ``value`` (Viser would set
  any attribute a client names: its callbacks, ``removed``, ``props``). A connection whose
  messages the lab refuses or cannot handle is logged once and closed after a few.
- :func:`reachable_urls`: the addresses a lab listening on every interface is reached at.
"""

from __future__ import annotations

import hmac
import ipaddress
import secrets
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from urllib.parse import parse_qs, urlsplit

#: Host names that mean this machine's loopback interface.
LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1", "[::1]"})
#: Messages the lab refuses (or Viser fails on) from one connection before it is closed.
MAX_BAD_MESSAGES = 5
#: An upload with no part for this long (s) no longer counts as in flight (the browser gave up).
STALLED_UPLOAD_S = 60.0
#: Messages a browser sends for its own connection's bookkeeping (its camera, localStorage
#: answers, render results): never a change to a lab, so a watcher may send them.
CONNECTION_MESSAGES = frozenset(
    {"ViewerCameraMessage", "LocalStorageGetItemResponseMessage", "GetRenderResponseMessage"}
)


def new_token() -> str:
    """A fresh access token (128 random bits, URL-safe)."""
    return secrets.token_urlsafe(16)


def access_token(host: str, given: str | None) -> str | None:
    """The lab's access token: ``given`` (``--token``; "none": no token), else a fresh one when
    ``host`` is beyond this machine's loopback (sharing on the network asks for one), else None."""
    if given is None:
        return None if is_loopback(host) else new_token()
    if not given.strip():
        raise ValueError("--token: empty (give a word, or none for no token)")
    return None if given.strip().lower() == "none" else given.strip()


def is_loopback(host: str) -> bool:
    """Whether ``host`` (a name or address) is this machine's loopback interface."""
    h = host.strip().lower()
    if h in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(h.strip("[]")).is_loopback
    except ValueError:
        return False


def _hostname(netloc: str) -> str:
    """``netloc`` ("host:port", "[::1]:port", "host") without its port, lower case."""
    return (urlsplit("//" + netloc).hostname or "").lower()


@dataclass(frozen=True)
class AccessPolicy:
    """What a websocket must show to open a lab.

    Attributes:
        bind_host: the address the server listens on ("127.0.0.1", "0.0.0.0", a name).
        token: the access token (None: none needed).
        allowed_origins: origins ("http://host:port") allowed besides the served host; "*" allows
            any (a reverse proxy that rewrites the Host header, say).
    """

    bind_host: str = "127.0.0.1"
    token: str | None = None
    allowed_origins: frozenset[str] = field(default_factory=frozenset)

    def refusal(self, path: str, headers: Mapping[str, str]) -> str | None:
        """Why a websocket opened at ``path`` with these request headers is refused (None: it
        is not). ``headers`` are looked up by their canonical names (Host, Origin)."""
        host = (headers.get("Host") or "").strip().lower()
        origin = (headers.get("Origin") or "").strip()
        if is_loopback(self.bind_host) and host and not is_loopback(_hostname(host)):
            return f"the lab listens on {self.bind_host} but was reached as {host!r}"
        # Browsers always send Origin on a websocket: a script without one is no web page.
        if origin and "*" not in self.allowed_origins and origin.rstrip("/") not in self.allowed_origins:
            served = urlsplit(origin).netloc.lower()
            if served != host:
                return f"origin {origin!r} is not the lab's own page ({host or 'no Host header'})"
        if self.token is not None and not hmac.compare_digest(_token_of(path).encode(), self.token.encode()):
            return "no valid access token (open the join URL the lab printed)"
        return None

    def join_url(self, http_url: str) -> str:
        """The URL to open: ``http_url`` itself, or with a token, a page whose websocket carries
        it (Viser's page connects to the ``websocket`` query parameter)."""
        if self.token is None:
            return http_url
        base = http_url.rstrip("/")
        ws = "wss" + base[5:] if base.startswith("https") else "ws" + base[4:]
        return f"{base}/?websocket={ws}/{self.token}"


def _token_of(path: str) -> str:
    """The token a websocket's request path carries: ``/TOKEN`` or ``?token=TOKEN``."""
    parts = urlsplit(path)
    query = parse_qs(parts.query).get("token")
    if query:
        return query[0]
    return parts.path.strip("/")


def reachable_urls(port: int, host: str = "0.0.0.0", token_url: Callable[[str], str] | None = None) -> list[str]:
    """The URLs at which a lab listening on ``host`` (every interface) is reached: this
    machine's non-loopback IPv4 addresses, then 127.0.0.1 (``token_url`` adds the token)."""
    found: list[str] = []
    try:  # the address of the default route (a UDP "connect" sends nothing)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect(("192.0.2.1", 9))
            found.append(s.getsockname()[0])
    except OSError:
        pass
    try:
        found += socket.gethostbyname_ex(socket.gethostname())[2]
    except OSError:
        pass
    addresses = [a for a in dict.fromkeys(found) if not is_loopback(a)] + ["127.0.0.1"]
    wrap = token_url or (lambda u: u)
    return [wrap(f"http://{a}:{port}") for a in addresses]


def warn_shared(host: str, port: int, token_url: Callable[[str], str], has_token: bool, out=None) -> None:
    """Say, when the lab listens beyond this machine, who can reach it and at which addresses."""
    if is_loopback(host):
        return
    out = out or sys.stderr
    who = "anyone with the join URL" if has_token else "ANYONE on the network (no --token)"
    print(f"warning: the lab listens on {host}: {who} can open a lab on this machine.", file=out)
    for url in reachable_urls(port, host, token_url):
        print(f"  {url}", file=out)


class MessageGuard:
    """Decides, before Viser does anything with it, whether a browser's message is applied.

    Args:
        may_drive: ``may_drive(client_id)``: whether that connection may change the shared
            GUI and scene (presenter mode: the presenter only; else a connection with its lab).
        on_refused: called with the client id when a message of a connection that may not drive
            is dropped (the lab tells that browser it is watching).
        log: where the one line about a misbehaving connection goes.
    """

    def __init__(
        self,
        may_drive: Callable[[int], bool],
        on_refused: Callable[[int], None] | None = None,
        log: Callable[[str], None] | None = None,
        *,
        max_upload_bytes: int | None = None,
        on_upload_refused: Callable[[int, str, str], None] | None = None,
    ) -> None:
        self.may_drive = may_drive
        self.on_refused = on_refused or (lambda _cid: None)
        self.log = log or (lambda line: print(line, file=sys.stderr))
        self.max_upload_bytes = max_upload_bytes
        # (client id, transfer uuid, message): tell the browser; Viser's copy is to be dropped.
        self.on_upload_refused = on_upload_refused or (lambda _cid, _tid, _msg: None)
        self._bad: dict[int, int] = {}
        self._lock = threading.Lock()
        # Both scopes see every message (the shared one first): it is judged once, at the first.
        self._verdicts: dict[int, tuple[object, bool]] = {}
        # Uploads per connection, by transfer uuid.
        self._uploads: dict[int, dict[str, _Upload]] = {}
        self.dropped = 0  # messages dropped (not allowed to drive, or malformed)

    def admit(self, client_id: int, message: object, shared: bool) -> bool:
        """Whether ``message`` from ``client_id`` reaches Viser's handlers of the shared GUI and
        scene (``shared``) or of the connection's own (``not shared``)."""
        with self._lock:
            seen = self._verdicts.pop(id(message), None)
        if seen is not None and seen[0] is message:
            ok = seen[1]
        else:
            ok = self._judge(client_id, message)
            with self._lock:
                if len(self._verdicts) > 4096:  # a message only one scope saw (a closing connection)
                    self._verdicts.clear()
                self._verdicts[id(message)] = (message, ok)
        if not ok:
            return False
        if shared and type(message).__name__ not in CONNECTION_MESSAGES and not self.may_drive(client_id):
            self.dropped += 1
            self.on_refused(client_id)
            return False
        return True

    def _judge(self, client_id: int, message: object) -> bool:
        """Whether the message is one a browser of the lab sends (once per message)."""
        kind = type(message).__name__
        why = None
        if kind == "GuiUpdateMessage" and not _sets_value_only(message):
            why = "a GUI update may set a widget's value only"
        elif kind == "FileTransferStartUpload":
            why = self._upload_started(client_id, message)
        elif kind == "FileTransferPart":
            why = self._upload_part(client_id, message)
        if why is None:
            return True
        self.dropped += 1
        if why:  # "" : refused, but no misbehaviour (an honest file over the limit)
            self.bad(client_id, kind, why)
        return False

    def _upload_started(self, client_id: int, message: object) -> str | None:
        size = getattr(message, "size_bytes", None)
        tid = str(getattr(message, "transfer_uuid", ""))
        name = str(getattr(message, "filename", "") or "upload")
        if isinstance(size, bool) or not isinstance(size, int) or size < 0:
            return f"an upload declared {size!r} bytes"
        cap = self.max_upload_bytes
        with self._lock:
            mine = self._uploads.setdefault(client_id, {})
            now = time.monotonic()
            # Completed ones (d < 0) and stalled ones (an upload the browser gave up) do not count.
            in_flight = sum(u.declared for u in mine.values() if u.declared >= 0 and now - u.last < STALLED_UPLOAD_S)
            over = cap is not None and (size > cap or in_flight + size > cap)
            if not over:
                mine[tid] = _Upload(size, 0, now)
        if over:
            assert cap is not None  # over only with a cap
            more = "" if size > cap else f" with {in_flight} bytes of other uploads still arriving"
            limit = f"the lab's upload limit of {cap / 2**20:.0f} MB"
            self.on_upload_refused(client_id, tid, f"{name}: {size / 2**20:.1f} MB{more} is over {limit}")
            return ""
        return None

    def _upload_part(self, client_id: int, message: object) -> str | None:
        tid = str(getattr(message, "transfer_uuid", ""))
        content = getattr(message, "content", b"")
        n = len(content) if isinstance(content, (bytes, bytearray)) else 0
        with self._lock:
            state = self._uploads.get(client_id, {}).get(tid)
            if state is None:
                return None  # not one we admitted: Viser ignores it (no such transfer)
            declared, received = state.declared, state.received
            if received + n <= declared:
                state.received += n
                state.last = time.monotonic()
                if state.received == declared:  # complete: no longer in flight, later parts refused
                    state.declared = -1 - declared
                    self._closed_uploads(client_id)
                return None
            self._uploads[client_id].pop(tid)
        if declared >= 0:  # not yet refused: Viser's buffered parts go
            self.on_upload_refused(client_id, tid, "an upload sent more bytes than it declared")
        return f"an upload sent more than the {max(declared, -1 - declared)} bytes it declared"

    def _closed_uploads(self, client_id: int) -> None:
        """Keep the last few completed uploads' ids (lock held): their late parts are refused."""
        mine = self._uploads[client_id]
        done = [t for t, u in mine.items() if u.declared < 0]
        for t in done[:-64]:
            del mine[t]

    def bad(self, client_id: int, kind: str, why: str) -> bool:
        """Count a refused or failing message of ``client_id``; True when the connection has
        sent too many and is to be closed. The first one is logged (one line)."""
        with self._lock:
            n = self._bad[client_id] = self._bad.get(client_id, 0) + 1
        if n == 1:
            self.log(
                f"lab: connection {client_id} sent a message the lab refuses ({kind}: {why}); "
                f"it is closed after {MAX_BAD_MESSAGES}"
            )
        return n >= MAX_BAD_MESSAGES

    def forget(self, client_id: int) -> None:
        """The connection closed: its count and its uploads' bookkeeping go."""
        with self._lock:
            self._bad.pop(client_id, None)
            self._uploads.pop(client_id, None)


@dataclass
class _Upload:
    """One upload of a connection: bytes declared (``-1 - declared`` once complete), bytes
    received, when a part last arrived (``time.monotonic()``)."""

    declared: int
    received: int
    last: float


def _sets_value_only(message: object) -> bool:
    """A browser's GUI update names one attribute, ``value`` (what Viser's page sends)."""
    updates = getattr(message, "updates", None)
    return isinstance(updates, dict) and set(updates) == {"value"}


def parse_origins(values: Iterable[str]) -> frozenset[str]:
    """``--allow-origin`` values as the policy compares them (no trailing slash)."""
    return frozenset(v.strip().rstrip("/") for v in values if v.strip())
