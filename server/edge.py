"""Limits at the edge, before a request reaches a route: how long and how large a request's headers
may be, how many connections are served, which ``Host`` and websocket ``Origin`` are answered, and
how fast wrong tokens are refused.

``uvicorn_options(settings)`` gives uvicorn's own limits (h11's header size, connections,
keep-alive, no websocket compression); ``HeaderTimeoutProtocol`` closes a connection whose first
request's headers do not arrive in time (uvicorn times out idle keep-alive connections, not a
client that sends its first headers slowly); ``HostGuard`` is the ASGI middleware for hosts and
origins; ``TokenThrottle`` counts wrong tokens per client address.
"""

from __future__ import annotations

import ipaddress
import json
import logging
import threading
import time
from collections import deque
from urllib.parse import urlsplit

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

log = logging.getLogger("colde.server")

LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")


class HeaderTimeoutProtocol(H11Protocol):
    """uvicorn's h11 protocol, closing a new connection whose first request's headers are not all
    in within ``header_timeout_s`` (set from the settings by ``uvicorn_options``)."""

    header_timeout_s = 10.0

    def connection_made(self, transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self.header_timer = self.loop.call_later(self.header_timeout_s, self.headers_too_slow)

    def handle_events(self) -> None:
        super().handle_events()
        if self.header_timer is not None and self.conn.their_state is not h11.IDLE:
            self.header_timer.cancel()  # the request line and headers are in
            self.header_timer = None

    def connection_lost(self, exc: Exception | None) -> None:
        if self.header_timer is not None:
            self.header_timer.cancel()
            self.header_timer = None
        super().connection_lost(exc)

    def headers_too_slow(self) -> None:
        self.header_timer = None
        if self.conn.their_state is h11.IDLE and not self.transport.is_closing():
            log.info(json.dumps({"event": "header_timeout", "client": _client(self.client)}))
            self.transport.close()


def uvicorn_options(settings) -> dict:
    """The edge limits as ``uvicorn.Config`` keyword arguments."""
    HeaderTimeoutProtocol.header_timeout_s = settings.header_timeout_s
    return {
        "http": HeaderTimeoutProtocol,
        "h11_max_incomplete_event_size": settings.max_header_bytes,  # request line and headers
        "limit_concurrency": settings.max_connections,  # beyond it: 503, no file descriptors run out
        "timeout_keep_alive": 5,
        "ws_per_message_deflate": False,  # nothing is inflated before its size is known
        "ws_max_size": settings.max_frame_bytes * 2 + 1024,
    }


def allowed_hosts(settings) -> tuple[str, ...] | None:
    """The ``Host`` names answered: loopback, the bind address and ``--allowed-host``; None (any
    host) when the server listens on every interface and no ``--allowed-host`` narrows it."""
    extra = tuple(h.lower() for h in settings.allowed_hosts)
    if settings.host in ("0.0.0.0", "::", "") and not extra:
        return None
    return tuple(dict.fromkeys((*LOOPBACK_NAMES, settings.host.lower(), *extra)))


def host_name(value: str) -> str:
    """``Host`` header -> its host name, lower case, without port or IPv6 brackets."""
    value = value.strip().lower()
    if value.startswith("["):
        return value[1 : value.find("]")] if "]" in value else value
    return value.rsplit(":", 1)[0] if value.count(":") == 1 else value


class HostGuard:
    """ASGI middleware: headers over ``max_header_bytes`` get 431; a request whose ``Host`` is not
    answered gets 421; a websocket handshake
    whose ``Origin`` is neither this server nor a ``--cors-origin`` is refused (403). Against DNS
    rebinding: a page of another site that resolves its own name to this server's address."""

    def __init__(self, app, settings) -> None:
        self.app = app
        self.hosts = allowed_hosts(settings)
        self.origins = {o.rstrip("/").lower() for o in settings.cors_origins}
        self.max_header_bytes = settings.max_header_bytes

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        raw = scope.get("headers", [])
        size = sum(len(k) + len(v) + 4 for k, v in raw) + len(scope.get("raw_path") or b"")
        if size > self.max_header_bytes:  # h11 bounds what it buffers; what came in one read is caught here
            return await _refuse(
                scope,
                receive,
                send,
                431,
                f"request headers of {size} bytes: over the {self.max_header_bytes}-byte limit",
            )
        headers = {k.decode("latin-1"): v.decode("latin-1") for k, v in raw}
        host = host_name(headers.get("host", ""))
        if self.hosts is not None and host not in self.hosts:
            log.info(json.dumps({"event": "host_refused", "host": host[:100], "client": _client(scope.get("client"))}))
            return await _refuse(scope, receive, send, 421, f"unknown Host {host[:100]!r}: not served here")
        origin = headers.get("origin")
        if scope["type"] == "websocket" and origin and not self.origin_ok(origin, host):
            log.info(json.dumps({"event": "origin_refused", "origin": origin[:100]}))
            return await _refuse(scope, receive, send, 403, f"websocket from origin {origin[:100]!r} refused")
        return await self.app(scope, receive, send)

    def origin_ok(self, origin: str, host: str) -> bool:
        """This server's own pages (same host name) or an allowed ``--cors-origin``."""
        if origin.rstrip("/").lower() in self.origins:
            return True
        parts = urlsplit(origin)
        return bool(parts.hostname) and parts.hostname.lower() in (host, *(() if self.hosts is None else self.hosts))


async def _refuse(scope, receive, send, status: int, detail: str) -> None:
    if scope["type"] == "websocket":
        await receive()  # websocket.connect
        await send(
            {
                "type": "websocket.http.response.start",
                "status": status,
                "headers": [(b"content-type", b"application/json")],
            }
        )
        await send({"type": "websocket.http.response.body", "body": json.dumps({"detail": detail}).encode()})
        return
    body = json.dumps({"detail": detail}).encode()
    await send({"type": "http.response.start", "status": status, "headers": [(b"content-type", b"application/json")]})
    await send({"type": "http.response.body", "body": body})


class TokenThrottle:
    """Wrong tokens per client address: more than ``limit`` within ``window_s`` and that client is
    refused (429 with ``Retry-After``) until the window has passed; each refusal starts a log event."""

    def __init__(self, limit: int = 20, window_s: float = 10.0) -> None:
        self.limit, self.window_s = limit, window_s
        self.failures: dict[str, deque[float]] = {}
        self.lock = threading.Lock()

    def retry_after(self, client: str) -> float:
        """Seconds until ``client`` may try again (0: now)."""
        now = time.monotonic()
        with self.lock:
            seen = self.failures.get(client)
            if not seen:
                return 0.0
            while seen and now - seen[0] > self.window_s:
                seen.popleft()
            if len(seen) < self.limit:
                return 0.0
            return max(0.1, self.window_s - (now - seen[0]))

    def failed(self, client: str) -> None:
        now = time.monotonic()
        with self.lock:
            seen = self.failures.setdefault(client, deque())
            seen.append(now)
            while len(seen) > self.limit + 1:
                seen.popleft()
            if len(self.failures) > 10_000:  # many addresses: keep the recent ones only
                for key in [k for k, v in self.failures.items() if not v or now - v[-1] > self.window_s]:
                    del self.failures[key]
        if len(seen) == self.limit:  # from now on refused until the window has passed
            log.warning(json.dumps({"event": "token_throttled", "client": client, "window_s": self.window_s}))


def _client(client) -> str:
    if not client:
        return ""
    host = client[0] if isinstance(client, (tuple, list)) else str(client)
    try:
        return str(ipaddress.ip_address(host))
    except ValueError:
        return str(host)[:64]
