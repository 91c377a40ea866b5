"""Access control (an ASGI middleware): the token when exposed, the Host header on loopback, and
cross-site request refusal for every state-changing request.

With a token, every HTTP request and websocket must carry it: `Authorization: Bearer <token>`,
the `ledpretext_token` cookie, or `?token=<token>`. A page opened with `?token=` gets the cookie
(HttpOnly, SameSite=Strict) and is redirected to the same URL without it, so the token leaves the
address bar; the cookie then also opens the 3D scene on its own port (cookies ignore ports).
Without a token (loopback), requests must name a loopback host, which defeats DNS rebinding.

A POST, PUT, PATCH or DELETE must also carry `Content-Type: application/json` or an
`X-Requested-With` header (neither can come from a cross-site form without a CORS preflight, which
this server never grants), and is refused (403) when `Sec-Fetch-Site` says another site sent it or
its `Origin` is not this server's; on loopback too, since any page the user visits can post to
127.0.0.1.
"""

from __future__ import annotations

import hmac
import json
from http.cookies import SimpleCookie
from urllib.parse import parse_qsl, urlencode

from app.settings import TOKEN_COOKIE, Settings

LOOPBACK_NAMES = {"127.0.0.1", "localhost", "::1", "[::1]"}
STATE_CHANGING = frozenset({"POST", "PUT", "PATCH", "DELETE"})
# Fetch metadata a browser sends for the dashboard's own requests ("none": typed by the user).
OWN_FETCH_SITES = frozenset({"same-origin", "none"})


class AccessMiddleware:
    def __init__(self, app, settings: Settings) -> None:
        self.app = app
        self.token = settings.token
        self.allowed_hosts = LOOPBACK_NAMES | {settings.host}

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
        refusal = cross_site_refusal(scope, headers)
        if refusal is not None:
            await _reply(scope, send, 403, refusal)
            return
        if self.token is None:
            host = headers.get("host", "")
            name = host.rsplit(":", 1)[0] if not host.startswith("[") else host.split("]")[0] + "]"
            if name not in self.allowed_hosts:
                await _reply(scope, send, 400, f"host {name!r} is not a loopback name")
                return
            await self.app(scope, receive, send)
            return
        query = parse_qsl(scope.get("query_string", b"").decode("latin-1"), keep_blank_values=True)
        from_query = [v for k, v in query if k == "token"]
        if any(self._ok(v) for v in from_query) or self._ok(_header_token(headers)):
            path = scope.get("path", "/")
            if from_query and scope["type"] == "http" and not path.startswith("/api/"):
                rest = urlencode([(k, v) for k, v in query if k != "token"])
                await _redirect(send, path + (f"?{rest}" if rest else ""), self.token)
                return
            await self.app(scope, receive, send)
            return
        await _reply(
            scope, send, 401,
            "missing or wrong token: open the URL printed at start (with ?token=...), or send "
            "'Authorization: Bearer <token>'",
        )  # fmt: skip

    def _ok(self, given: str | None) -> bool:
        assert self.token is not None
        return bool(given) and hmac.compare_digest(given.encode(), self.token.encode())


def cross_site_refusal(scope, headers: dict[str, str]) -> str | None:
    """Why a state-changing request looks sent by another site (None when it does not)."""
    if scope["type"] != "http" or scope.get("method", "GET").upper() not in STATE_CHANGING:
        return None
    fetch_site = headers.get("sec-fetch-site")
    if fetch_site is not None and fetch_site.lower() not in OWN_FETCH_SITES:
        return f"refused: a {fetch_site} request may not change anything here"
    origin = headers.get("origin")
    if origin is not None and origin.split("://", 1)[-1].lower() != headers.get("host", "").lower():
        return f"refused: the request's origin {origin!r} is not this dashboard"
    media = headers.get("content-type", "").split(";", 1)[0].strip().lower()
    if media != "application/json" and "x-requested-with" not in headers:
        return (
            "refused: a request that changes something needs 'Content-Type: application/json' "
            "or an 'X-Requested-With' header"
        )
    return None


def _header_token(headers: dict[str, str]) -> str | None:
    auth = headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        return auth[7:].strip()
    cookie = SimpleCookie()
    try:
        cookie.load(headers.get("cookie", ""))
    except Exception:
        return None
    return cookie[TOKEN_COOKIE].value if TOKEN_COOKIE in cookie else None


async def _reply(scope, send, status: int, detail: str) -> None:
    if scope["type"] == "websocket":
        await send({"type": "websocket.close", "code": 4401 if status == 401 else 4400})
        return
    body = json.dumps({"detail": detail}).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
                *([(b"www-authenticate", b"Bearer")] if status == 401 else []),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


async def _redirect(send, location: str, token: str) -> None:
    cookie = f"{TOKEN_COOKIE}={token}; Path=/; HttpOnly; SameSite=Strict"
    await send(
        {
            "type": "http.response.start",
            "status": 303,
            "headers": [
                (b"location", location.encode("latin-1")),
                (b"set-cookie", cookie.encode("latin-1")),
                (b"content-length", b"0"),
            ],
        }
    )
    await send({"type": "http.response.body", "body": b""})
