"""What a web page cannot do to the app: Origin/Host checks, security headers, sane paths.

Viser serves its client and its websocket on one port through ``websockets``' server
and has no hook for the opening handshake, so :func:`install` wraps the
``websockets.asyncio.server.serve`` call viser makes (and only that one: it is
recognised by viser's ``viser_http_server`` request handler) to

- answer 403 to a websocket handshake whose ``Origin`` is not the app's own
  (``http://127.0.0.1:PORT``, ``localhost``, ``[::1]`` or the ``--host`` given), and to
  any request whose ``Host`` is foreign (DNS rebinding: a page on ``evil.example``
  whose name now points at 127.0.0.1);
- answer 404, not 500, to paths with a segment longer than 255 bytes;
- add a Content-Security-Policy, ``X-Frame-Options: DENY``, ``nosniff`` and
  ``Referrer-Policy`` to every HTTP response;
- cap one incoming websocket message at :data:`MAX_MESSAGE_BYTES` (viser's client
  sends uploads in 512 KiB parts; viser's own default is 50 MB).

A handshake without ``Origin`` is accepted: browsers always send one, so such a
client is a program on this machine, not a web page. This hooks viser internals;
pyproject.toml pins the viser versions it was tested with.
"""

from __future__ import annotations

import functools
import http
import ipaddress
import socket
import threading
from typing import Any
from urllib.parse import unquote, urlsplit

import websockets.asyncio.server
from websockets.datastructures import Headers
from websockets.http11 import Response

MAX_MESSAGE_BYTES = 4 * 1024 * 1024
MAX_SEGMENT_BYTES = 255
MAX_PATH_CHARS = 2048

LOOPBACK_NAMES = ("127.0.0.1", "localhost", "::1")

SECURITY_HEADERS = {
    "X-Frame-Options": "DENY",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cross-Origin-Opener-Policy": "same-origin",
}


def content_security_policy(host: str | None) -> str:
    """The CSP viser's client still works under.

    Its index.html is one inline script that unpacks a WebAssembly zstd decoder and
    inserts the app as an inline module, so scripts need 'unsafe-inline' and
    'wasm-unsafe-eval', and the bundle evaluates a string as code once ('unsafe-eval':
    without it Chromium reports a page error); styles are injected at run time
    ('unsafe-inline'). What the
    policy does hold: no framing, no plugins, no <base> or form tricks, and no
    connection to any server but this one.
    """
    ws = f" ws://{host} wss://{host}" if host else ""
    return (
        "default-src 'self'; "
        "script-src 'self' 'unsafe-inline' 'unsafe-eval' 'wasm-unsafe-eval' blob:; "
        "style-src 'self' 'unsafe-inline'; "
        "img-src 'self' data: blob:; font-src 'self' data:; media-src 'self' data: blob:; "
        f"connect-src 'self'{ws} data: blob:; worker-src 'self' blob:; "
        "object-src 'none'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
    )


def _host_names(bind_host: str) -> set[str]:
    """Host names (no port) a request to this server may carry."""
    names = {n.lower() for n in LOOPBACK_NAMES}
    bind = bind_host.strip().lower().strip("[]")
    if bind in ("", "0.0.0.0", "::"):
        # Bound to every interface on purpose: also this machine's own names. IP
        # literals are checked in `host_allowed` (a rebinding attack needs a name).
        names |= {socket.gethostname().lower(), socket.getfqdn().lower()}
    else:
        names.add(bind)
    return names


def _split_host(value: str) -> tuple[str, int | None] | None:
    """``host[:port]`` (IPv6 in brackets) → (lower-case host, port or None)."""
    value = value.strip()
    if not value or len(value) > 300 or any(c in value for c in "/@?#\\ \t"):
        return None
    try:
        parts = urlsplit(f"//{value}")
        host, port = parts.hostname, parts.port
    except ValueError:
        return None
    if host is None:
        return None
    return host.lower(), port


def host_allowed(value: str | None, *, bind_host: str, port: int) -> bool:
    """True when a ``Host`` header names this server (its own host and port)."""
    if value is None:
        return False
    split = _split_host(value)
    if split is None:
        return False
    host, p = split
    if (p if p is not None else 80) != port:
        return False
    if host in _host_names(bind_host):
        return True
    if bind_host.strip().strip("[]") in ("", "0.0.0.0", "::"):
        try:
            ipaddress.ip_address(host)
            return True
        except ValueError:
            return False
    return False


def origin_allowed(origin: str | None, *, bind_host: str, port: int) -> bool:
    """True for no Origin (not a browser) or ``http(s)://`` + an allowed host:port."""
    if origin is None:
        return True
    try:
        parts = urlsplit(origin.strip())
    except ValueError:
        return False
    if parts.scheme not in ("http", "https") or parts.path not in ("", "/") or parts.query:
        return False
    return host_allowed(parts.netloc, bind_host=bind_host, port=port)


def _forbidden(text: str) -> Response:
    body = text.encode()
    headers = Headers({"Content-Type": "text/plain; charset=utf-8", "Content-Length": str(len(body))})
    return Response(http.HTTPStatus.FORBIDDEN, "Forbidden", headers, body)


def _not_found() -> Response:
    return Response(http.HTTPStatus.NOT_FOUND, "NOT FOUND", Headers({"Content-Length": "9"}), b"NOT FOUND")


def _path_too_long(path: str) -> bool:
    path = path.partition("?")[0]
    if len(path) > MAX_PATH_CHARS:
        return True
    decoded = unquote(path).replace("\\", "/")
    return any(len(seg.encode("utf-8", "surrogatepass")) > MAX_SEGMENT_BYTES for seg in decoded.split("/"))


def guard_request(connection: Any, request: Any, *, bind_host: str) -> Response | None:
    """Refuse a foreign Host or Origin (403) or an over-long path (404); else None."""
    try:
        port = int(connection.local_address[1])
    except (AttributeError, IndexError, TypeError, ValueError):
        return _forbidden("unknown local address")
    headers = request.headers
    hosts = headers.get_all("Host")
    if len(hosts) != 1 or not host_allowed(hosts[0], bind_host=bind_host, port=port):
        return _forbidden("This server only answers requests addressed to itself (Host header).")
    if headers.get("Upgrade", "").lower() == "websocket":
        origins = headers.get_all("Origin")
        if len(origins) > 1 or not origin_allowed(origins[0] if origins else None, bind_host=bind_host, port=port):
            return _forbidden("Websocket connections are only accepted from this app's own page (Origin).")
        return None
    if _path_too_long(request.path):
        return _not_found()
    return None


def _add_headers(connection: Any, request: Any, response: Any) -> Any:
    if response is None:
        return None
    for key, value in SECURITY_HEADERS.items():
        if key not in response.headers:
            response.headers[key] = value
    if "Content-Security-Policy" not in response.headers:
        host = None
        if request is not None:
            hosts = request.headers.get_all("Host")
            host = hosts[0] if len(hosts) == 1 else None
        response.headers["Content-Security-Policy"] = content_security_policy(host)
    return response


_original_serve = websockets.asyncio.server.serve
_install_lock = threading.Lock()


def _is_viser(process_request: Any) -> bool:
    return "viser_http_server" in getattr(process_request, "__qualname__", "")


def _guarded_serve(handler: Any, host: Any = None, port: Any = None, **kwargs: Any) -> Any:
    viser_pr = kwargs.get("process_request")
    if not _is_viser(viser_pr):
        return _original_serve(handler, host, port, **kwargs)
    bind_host = str(host or "")

    def process_request(connection: Any, request: Any) -> Any:
        refused = guard_request(connection, request, bind_host=bind_host)
        if refused is not None:
            return refused
        return viser_pr(connection, request)

    kwargs["process_request"] = process_request
    kwargs["process_response"] = _add_headers
    kwargs["max_size"] = min(kwargs.get("max_size") or MAX_MESSAGE_BYTES, MAX_MESSAGE_BYTES)
    return _original_serve(handler, host, port, **kwargs)


functools.update_wrapper(_guarded_serve, _original_serve)


def install() -> None:
    """Route viser's ``serve`` call through the guard (idempotent; other callers unchanged)."""
    with _install_lock:
        websockets.asyncio.server.serve = _guarded_serve  # type: ignore[assignment]
