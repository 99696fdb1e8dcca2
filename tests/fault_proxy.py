"""A fault-injecting HTTP proxy between a store client and moto's S3 server, on localhost:
every request is forwarded as it came, except those a planned fault matches, which are
answered 503 SlowDown without reaching the server (``slowdown``), cut before the server
sees them (``reset-before``), forwarded and then cut before the client gets the answer
(``reset-after``: the server acted, the response is lost), or answered with half of its
body before the connection is cut (``short-body``: a read that returns fewer bytes than
the object has); ``hang`` holds a request unanswered (never forwarded) until the test
releases it, so that a process can be killed with its upload half done.

Written here (on the standard library's HTTP server and client) rather than taken from a
fault-injection library because the faults must be chosen per S3 request kind (a part, a
completion, a conditional put) and one of them must reach the server first, which a
generic TCP chaos proxy (toxiproxy and the like, none installable here as a Python
package) does not do."""

from __future__ import annotations

import http.client
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import urlsplit

Match = Callable[[str, str, dict[str, str]], bool]  # (method, path+query, headers) -> it?
HOP = {"connection", "keep-alive", "proxy-connection", "transfer-encoding", "upgrade"}


@dataclass
class Fault:
    kind: str  # slowdown | reset-before | reset-after | short-body | hang
    match: Match
    times: int = 1


@dataclass
class Plan:
    """The faults still to inject, and what was injected (kind, method, path)."""

    faults: list[Fault] = field(default_factory=list)
    injected: list[tuple[str, str, str]] = field(default_factory=list)
    requests: int = 0  # every request seen
    release: threading.Event = field(default_factory=threading.Event)  # ends a hang
    lock: threading.Lock = field(default_factory=threading.Lock)

    def take(self, method: str, path: str, headers: dict[str, str]) -> str | None:
        with self.lock:
            self.requests += 1
            for f in self.faults:
                if f.times > 0 and f.match(method, path, headers):
                    f.times -= 1
                    self.injected.append((f.kind, method, path))
                    return f.kind
        return None


def _handler(upstream: str, plan: Plan) -> type[BaseHTTPRequestHandler]:
    target = urlsplit(upstream)

    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def log_message(self, *args: object) -> None:
            pass

        def _forward(self) -> None:
            length = int(self.headers.get("Content-Length") or 0)
            body = self.rfile.read(length) if length else b""
            fault = plan.take(self.command, self.path,
                              {k.lower(): v for k, v in self.headers.items()})
            if fault == "hang":  # the request is held, never forwarded, until released
                plan.release.wait(300)
                fault = "reset-before"
            if fault == "reset-before":
                self.close_connection = True
                self.connection.close()
                return
            if fault == "slowdown":
                msg = (b'<?xml version="1.0" encoding="UTF-8"?><Error><Code>SlowDown</Code>'
                       b"<Message>Please reduce your request rate.</Message></Error>")
                self.send_response(503)
                self.send_header("Content-Type", "application/xml")
                self.send_header("Content-Length", str(len(msg)))
                self.end_headers()
                self.wfile.write(msg)
                return
            conn = http.client.HTTPConnection(target.hostname or "127.0.0.1", target.port,
                                              timeout=120)
            headers = {k: v for k, v in self.headers.items() if k.lower() not in HOP}
            conn.request(self.command, self.path, body=body, headers=headers)
            resp = conn.getresponse()
            data = resp.read()
            conn.close()
            if fault == "reset-after":
                self.close_connection = True
                self.connection.close()
                return
            self.send_response(resp.status, resp.reason)
            head = self.command == "HEAD"  # its Content-Length is the object's, as sent
            for k, v in resp.getheaders():
                if k.lower() not in HOP and (head or k.lower() != "content-length"):
                    self.send_header(k, v)
            if not head:
                self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            if fault == "short-body" and len(data) > 1:  # half the body, then cut
                self.wfile.write(data[: len(data) // 2])
                self.close_connection = True
                self.connection.close()
                return
            if self.command != "HEAD":
                self.wfile.write(data)

        do_GET = do_PUT = do_POST = do_DELETE = do_HEAD = _forward

    return Handler


@contextmanager
def fault_proxy(upstream: str, plan: Plan) -> Iterator[str]:
    """A proxy to ``upstream`` on a free localhost port; yields its endpoint URL."""
    class Server(ThreadingHTTPServer):
        def handle_error(self, request: object, client_address: object) -> None:
            pass  # a client that gave up on a cut connection: an injected fault's echo

    server = Server(("127.0.0.1", 0), _handler(upstream, plan))
    server.daemon_threads = True
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()
