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
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from urllib.parse import parse_qs, urlsplit

#: Host names that mean this machine's loopback interface.
LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1", "[::1]"})
#: Messages the lab refuses (or Viser fails on) from one connection before it is closed.
MAX_BAD_MESSAGES = 5
#: Messages a browser sends for its own connection's bookkeeping (its camera, localStorage
#: answers, render results): never a change to a lab, so a watcher may send them.
CONNECTION_MESSAGES = frozenset(
    {"ViewerCameraMessage", "LocalStorageGetItemResponseMessage", "GetRenderResponseMessage"}
)


def new_token() -> str:
    """A fresh access token (128 random bits, URL-safe)."""
    return secrets.token_urlsafe(16)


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
    ) -> None:
        self.may_drive = may_drive
        self.on_refused = on_refused or (lambda _cid: None)
        self.log = log or (lambda line: print(line, file=sys.stderr))
        self._bad: dict[int, int] = {}
        self._lock = threading.Lock()
        self.dropped = 0  # messages dropped (not allowed to drive, or malformed)

    def admit(self, client_id: int, message: object, shared: bool) -> bool:
        """Whether ``message`` from ``client_id`` reaches Viser's handlers of the shared GUI and
        scene (``shared``) or of the connection's own (``not shared``)."""
        kind = type(message).__name__
        if kind == "GuiUpdateMessage" and not _sets_value_only(message):
            if not shared:  # counted once: both scopes see every message
                self.bad(client_id, kind, "a GUI update may set a widget's value only")
            self.dropped += 1
            return False
        if shared and kind not in CONNECTION_MESSAGES and not self.may_drive(client_id):
            self.dropped += 1
            self.on_refused(client_id)
            return False
        return True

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
        """The connection closed: its count goes."""
        with self._lock:
            self._bad.pop(client_id, None)


def _sets_value_only(message: object) -> bool:
    """A browser's GUI update names one attribute, ``value`` (what Viser's page sends)."""
    updates = getattr(message, "updates", None)
    return isinstance(updates, dict) and set(updates) == {"value"}


def parse_origins(values: Iterable[str]) -> frozenset[str]:
    """``--allow-origin`` values as the policy compares them (no trailing slash)."""
    return frozenset(v.strip().rstrip("/") for v in values if v.strip())
