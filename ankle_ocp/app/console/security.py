"""The console's guards for a server that can move a foot: where it listens, who may use it, which
requests may act.

* :func:`parse_bind`: ``HOST:PORT``; loopback (127.0.0.0/8, ::1, localhost) needs no login, any
  other address needs the start-up token (:class:`Sessions`, as notebook servers do).
* :class:`Sessions`: a random session id in an HttpOnly, SameSite=Strict cookie, with its CSRF
  token (sent back by every POST in a header or form field) and whether it has logged in.
* :func:`origin_allowed` / :func:`host_allowed`: the ``Host`` header must name this server (no DNS
  rebinding) and a POST's or a WebSocket's ``Origin`` must be this server's own.
* :func:`safe_file`: a download path resolved inside the store and nowhere else.
"""
from __future__ import annotations

import hmac
import ipaddress
import secrets
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

from ankle_ocp.errors import BadInput

DEFAULT_BIND = "127.0.0.1:8765"
COOKIE = "ankle_console"
CSRF_HEADER = "x-csrf-token"
CSRF_FIELD = "csrf"
#: a session not seen for this long is forgotten (s)
SESSION_IDLE_S = 12 * 3600.0


def parse_bind(text: str, option: str = "--bind") -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:PORT`` for IPv6) → (host, port); one line naming what is wrong."""
    s = str(text).strip()
    if s.startswith("["):
        host, sep, rest = s[1:].partition("]")
        port_text = rest[1:] if rest.startswith(":") else ""
        ok = bool(sep) and rest.startswith(":")
    else:
        host, ok, port_text = s.rpartition(":")
        ok = bool(ok) and bool(host)
    if not ok:
        raise BadInput(f"expected HOST:PORT (e.g. {DEFAULT_BIND}), got {text!r}", where=option)
    try:
        port = int(port_text)
    except ValueError:
        raise BadInput(f"the port must be a whole number, got {port_text!r}", where=option) from None
    if not 0 <= port <= 65535:
        raise BadInput(f"the port must be 0 to 65535, got {port}", where=option)
    if host != "localhost":
        try:
            ipaddress.ip_address(host)
        except ValueError:
            raise BadInput(f"expected an IP address (or localhost), got {host!r}", where=option) from None
    return host, port


def is_loopback(host: str) -> bool:
    """127.0.0.0/8, ::1 or localhost: reachable from this computer only."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def host_names(host: str, port: int) -> set[str]:
    """The ``Host`` header values that name this server (anything else is refused: DNS rebinding)."""
    names = {host}
    if is_loopback(host):
        names |= {"127.0.0.1", "localhost", "::1"}
    out = set()
    for n in names:
        h = f"[{n}]" if ":" in n else n
        out |= {f"{h}:{port}"}
        if port == 80:
            out.add(h)
    return out


def host_allowed(host_header: str | None, allowed: set[str]) -> bool:
    return host_header is not None and host_header.lower() in allowed


def origin_allowed(origin: str | None, allowed_hosts: set[str]) -> bool:
    """A browser's ``Origin`` is this server's own (http://<one of its host names>). A missing
    Origin is refused: every browser sends one with a WebSocket and a fetch POST."""
    if not origin:
        return False
    for scheme in ("http://", "https://"):
        if origin.lower().startswith(scheme):
            return origin.lower()[len(scheme):].rstrip("/") in allowed_hosts
    return False


@dataclass
class Session:
    sid: str
    csrf: str
    logged_in: bool
    created: float = field(default_factory=time.monotonic)
    seen: float = field(default_factory=time.monotonic)
    tabs: set[str] = field(default_factory=set)     #: the page ids this session was given


class Sessions:
    """Browser sessions by cookie id. On loopback every session is logged in; elsewhere only after
    the start-up token was given (:meth:`login`)."""

    def __init__(self, token: str, login_required: bool):
        self.token = token
        self.login_required = login_required
        self._by_sid: dict[str, Session] = {}
        self._lock = threading.Lock()

    def get(self, sid: str | None) -> Session | None:
        if not sid:
            return None
        with self._lock:
            s = self._by_sid.get(sid)
            now = time.monotonic()
            if s is not None and now - s.seen > SESSION_IDLE_S:
                del self._by_sid[sid]
                return None
            if s is not None:
                s.seen = now
            return s

    def new(self) -> Session:
        s = Session(secrets.token_urlsafe(24), secrets.token_urlsafe(24), logged_in=not self.login_required)
        with self._lock:
            self._by_sid[s.sid] = s
        return s

    def login(self, session: Session, token: str) -> bool:
        """The start-up token given (compared in constant time): the session may now act."""
        ok = hmac.compare_digest(str(token).encode(), self.token.encode())
        if ok:
            session.logged_in = True
        return ok

    def new_tab(self, session: Session) -> str:
        tab = secrets.token_urlsafe(12)
        with self._lock:
            session.tabs.add(tab)
        return tab

    @staticmethod
    def csrf_ok(session: Session | None, given: str | None) -> bool:
        return session is not None and bool(given) and hmac.compare_digest(str(given).encode(), session.csrf.encode())


def new_token() -> str:
    return secrets.token_hex(24)


def safe_file(root: Path, rel: str) -> Path:
    """``root/rel`` as a regular file inside ``root`` (symbolic links resolved), else BadInput:
    no absolute path, no '..', no backslash or NUL, nothing that resolves outside the store."""
    if not rel or "\x00" in rel or "\\" in rel:
        raise BadInput("not a file of the store", where="path")
    p = PurePosixPath(rel)
    if p.is_absolute() or any(part in ("..", ".", "") for part in rel.split("/")):
        raise BadInput("not a file of the store", where="path")
    base = root.resolve()
    full = (base / p).resolve()
    if not full.is_relative_to(base) or not full.is_file():
        raise BadInput("not a file of the store", where="path")
    return full
