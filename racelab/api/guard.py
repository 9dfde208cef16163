"""The API's front door, a pure ASGI middleware: Host check, authentication and the request-size limit, all
decided before the app (or anything else) reads a byte of the body.

Order, for every HTTP request:

1. Host header (only when the server binds to loopback): localhost, 127.0.0.1 or [::1] with any port, else
   400. A web page on another origin cannot then reach the API through DNS rebinding.
2. Token: a state-changing request (any method but GET, HEAD and OPTIONS) needs the write token; a read
   needs the read token or the write token when `Settings.reads_need_token`. Else 401, without reading the
   body. /healthz, /openapi.json and the docs stay open.
3. Size: a Content-Length above `Settings.max_body_bytes` is a 413 at once; a body without one is counted as
   it streams and is a 413 as soon as it passes the limit. The body (at most the limit) is then handed to
   the app as it came.
"""

from __future__ import annotations

import hmac
import json
import re
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

from racelab.api.settings import Settings

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

#: Paths that need no token: liveness and the API's own description.
OPEN_PATHS = frozenset({"/healthz", "/openapi.json", "/docs", "/docs/oauth2-redirect", "/redoc"})
READ_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
_LOOPBACK_HOST = re.compile(r"^(localhost|127\.0\.0\.1|\[::1\])(:\d{1,5})?$", re.IGNORECASE)


def bearer(headers: list[tuple[bytes, bytes]]) -> str | None:
    """The token of an `Authorization: Bearer <token>` header, if any."""
    for name, value in headers:
        if name.lower() == b"authorization":
            text = value.decode("latin-1").strip()
            if text[:7].lower() == "bearer ":
                return text[7:].strip() or None
            return None
    return None


def token_matches(given: str | None, *expected: str | None) -> bool:
    """Constant-time comparison against each configured token."""
    if not given:
        return False
    ok = False
    for token in expected:
        if token:
            ok |= hmac.compare_digest(given.encode(), token.encode())
    return ok


def _header(headers: list[tuple[bytes, bytes]], name: bytes) -> list[bytes]:
    return [v for k, v in headers if k.lower() == name]


async def _reply(send: Send, status: int, detail: str, headers: dict[str, str] | None = None) -> None:
    body = json.dumps({"detail": detail}).encode()
    raw = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
           (b"connection", b"close")]
    raw += [(k.lower().encode(), v.encode()) for k, v in (headers or {}).items()]
    await send({"type": "http.response.start", "status": status, "headers": raw})
    await send({"type": "http.response.body", "body": body})


UNAUTHORIZED = "a valid bearer token is required (Authorization: Bearer <RACELAB_API_TOKEN>)"
UNAUTHORIZED_READ = ("reads need a bearer token on a server bound beyond loopback "
                     "(Authorization: Bearer <RACELAB_API_READ_TOKEN or RACELAB_API_TOKEN>)")


class Guard:
    """See the module docstring. `settings` is read on every request (tests may change it)."""

    def __init__(self, app: ASGIApp, settings: Settings) -> None:
        self.app = app
        self.settings = settings

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Host, token, size; then the app with the body as it came."""
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        s = self.settings
        headers = scope.get("headers") or []
        if s.loopback:
            hosts = _header(headers, b"host")
            if len(hosts) != 1 or not _LOOPBACK_HOST.fullmatch(hosts[0].decode("latin-1")):
                await _reply(send, 400, "this server answers only to Host: localhost, 127.0.0.1 or [::1] "
                                        "(it is bound to loopback)")
                return
        method = scope.get("method", "GET").upper()
        path = scope.get("path", "")
        if path not in OPEN_PATHS:
            given = bearer(headers)
            if method not in READ_METHODS:
                if not token_matches(given, s.token):
                    await _reply(send, 401, UNAUTHORIZED, {"WWW-Authenticate": "Bearer"})
                    return
            elif s.reads_need_token and not token_matches(given, s.token, s.read_token):
                await _reply(send, 401, UNAUTHORIZED_READ, {"WWW-Authenticate": "Bearer"})
                return
        limit = s.max_body_bytes
        too_large = f"request body over {limit} bytes (RACELAB_API_MAX_BODY_BYTES)"
        lengths = _header(headers, b"content-length")
        if lengths:
            try:
                declared = {int(v) for v in lengths}
            except ValueError:
                await _reply(send, 400, "Content-Length is not a number")
                return
            if len(declared) != 1 or min(declared) < 0:
                await _reply(send, 400, "conflicting or negative Content-Length")
                return
            if declared.pop() > limit:
                await _reply(send, 413, too_large)
                return
        if method in READ_METHODS and not lengths and not _header(headers, b"transfer-encoding"):
            await self.app(scope, receive, send)  # no body
            return
        chunks, size = [], 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > limit:
                await _reply(send, 413, too_large)
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()  # the disconnect, when it comes

        await self.app(scope, replay, send)
