"""The local web page of ``dance2video serve``: upload a song, choose style, dancer, seed,
preview and size, watch the job go through features -> dance -> skeleton -> frames ->
encoding, then play and download the mp4.

Python's own HTTP server and one hand-written page (renderer/assets/web.html): nothing
is loaded from outside (no CDN, no fonts, no analytics) and nothing beyond the core
dependencies is installed. The jobs themselves: renderer/app/web_jobs.py.

Every GET is answered to HEAD as well (the same status and headers, no body). Requests that
change state (POST, DELETE) must come from the page itself: an ``Origin`` header, when the
browser sends one, must name the host the request was sent to. Served on a loopback address,
the server answers only requests whose ``Host`` is a loopback name (a web site reached through
DNS rebinding sends its own name and is refused); served elsewhere, it answers loopback names,
IP addresses, the name it was started on and this machine's own names, and asks for the
access token it printed at start (as Jupyter does: ``?token=`` once, then a cookie). A POST
must carry a JSON or octet-stream body, which no cross-site form can send. Slow clients time
out, connections are capped, and the queue and uploads are bounded (429, 413).
"""

from __future__ import annotations

import hmac
import ipaddress
import json
import logging
import os
import re
import secrets
import select
import shutil
import socket
import sys
import tempfile
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from pathlib import Path
from urllib.parse import parse_qs, urlparse

from generator.contract.errors import InputError

from renderer.app.web_jobs import PROG, App, Busy

log = logging.getLogger("dance2video.web")
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
JOB_URL = r"/api/jobs/([0-9a-f]{12})"
TOKEN_COOKIE = "dance2video_token"
TOKEN_HEADER = "X-Dance2video-Token"
POST_TYPES = ("application/json", "application/octet-stream")  # never sent by a cross-site form
CLIENT_TIMEOUT = 30.0  # seconds a client may stay silent (headers or body)
MAX_CONNECTIONS = 32  # open connections at once; more are turned away


def _host_name(host: str) -> str:
    """'127.0.0.1:7860' -> '127.0.0.1', '[::1]:7860' -> '::1', 'Example.com' -> 'example.com'."""
    host = host.strip().lower()
    if host.startswith("["):
        return host[1:].split("]", 1)[0]
    return host.rsplit(":", 1)[0] if host.count(":") == 1 else host


def _is_loopback_name(name: str) -> bool:
    if name in LOOPBACK_NAMES or name.endswith(".localhost"):
        return True
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        return False


def _is_ip(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
        return True
    except ValueError:
        return False


class Handler(BaseHTTPRequestHandler):
    app: App = None
    server_version = "dance2video"
    timeout = CLIENT_TIMEOUT  # a slow client (headers or body) is dropped, not waited for

    def log_message(self, fmt, *args):  # one quiet line a request, on the server's log
        log.debug("%s %s", self.address_string(), fmt % args)

    def _json(self, obj, status=HTTPStatus.OK) -> None:
        body = json.dumps(obj).encode()
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self._body(body)

    def _body(self, data: bytes) -> None:
        if self.command != "HEAD":
            self.wfile.write(data)

    def _host_allowed(self, host: str) -> bool:
        name = _host_name(host)
        if _is_loopback_name(name):
            return True
        if self.app.loopback_only:
            return False
        # Off loopback: an IP address (DNS rebinding needs a name), the name it was started
        # on, this machine's own names and those given with --allow-host.
        return _is_ip(name) or name in self.server.allowed_hosts

    def _token_ok(self) -> bool:
        token = self.app.token
        if token is None:
            return True
        given = [self.headers.get(TOKEN_HEADER, "")]
        given += parse_qs(urlparse(self.path).query).get("token", [])
        for part in self.headers.get("Cookie", "").split(";"):
            name, _, value = part.strip().partition("=")
            if name == TOKEN_COOKIE:
                given.append(value)
        return any(hmac.compare_digest(g.encode(), token.encode()) for g in given if g)

    def _refusal(self, changes_state: bool) -> tuple[HTTPStatus, str] | None:
        """Why a request from somewhere else than the page is refused (None: it is not): a
        ``Host`` not on the allow-list; off loopback, no access token; for a change of state,
        an ``Origin`` or ``Sec-Fetch-Site`` of another site, or a POST body of a type a
        cross-site form can send."""
        host = self.headers.get("Host", "")
        if not self._host_allowed(host):
            return HTTPStatus.FORBIDDEN, f"this server answers only to this machine's own names, not to Host {host!r}"
        if not self._token_ok():
            return HTTPStatus.UNAUTHORIZED, (
                "this page needs the access token that 'dance2video serve' printed "
                "when it started: open the address it printed (with ?token=...)"
            )
        if not changes_state:
            return None
        origin = self.headers.get("Origin")
        if origin is not None and urlparse(origin).netloc.lower() != host.strip().lower():
            return HTTPStatus.FORBIDDEN, f"a request from another page ({origin}) cannot change anything here"
        if self.headers.get("Sec-Fetch-Site", "same-origin") not in ("same-origin", "none"):
            return HTTPStatus.FORBIDDEN, "a request from another page cannot change anything here"
        ctype = self.headers.get("Content-Type", "").split(";")[0].strip().lower()
        if self.command == "POST" and ctype not in POST_TYPES:
            return HTTPStatus.FORBIDDEN, (
                f"a change must be sent as {' or '.join(POST_TYPES)}, not "
                f"{ctype or 'without a content type'} (as a form of another page would)"
            )
        return None

    def _refused(self, changes_state: bool, length: int = 0) -> bool:
        """Answer 403 or 401 (and True) to a refused request, its body read away first."""
        refusal = self._refusal(changes_state)
        if refusal is None:
            return False
        status, why = refusal
        if length > 0:
            self._discard(length)
        self.close_connection = True
        self._json({"error": f"{PROG}: error: {why}"}, status)
        return True

    def do_HEAD(self) -> None:
        self.do_GET()

    def _error(self, err: InputError, status=HTTPStatus.BAD_REQUEST) -> None:
        self._json({"error": f"{PROG}: error: {err}"}, status)

    def do_GET(self) -> None:
        if self._refused(changes_state=False):
            return
        url = urlparse(self.path)
        if self.app.token is not None and "token" in parse_qs(url.query):
            # The printed address's token becomes a cookie of this page only, and leaves the URL.
            self.send_response(HTTPStatus.SEE_OTHER)
            self.send_header("Location", url.path or "/")
            self.send_header("Set-Cookie", f"{TOKEN_COOKIE}={self.app.token}; Path=/; HttpOnly; SameSite=Strict")
            self.send_header("Content-Length", "0")
            self.end_headers()
            return
        if url.path in ("/", "/index.html"):
            body = (resources.files("renderer") / "assets" / "web.html").read_bytes()
            self.send_response(HTTPStatus.OK)
            self.send_header("Content-Type", "text/html; charset=utf-8")
            self.send_header("Content-Length", str(len(body)))
            self.send_header(
                "Content-Security-Policy",
                "default-src 'self'; style-src 'self' 'unsafe-inline'; "
                "script-src 'self' 'unsafe-inline'; media-src 'self' blob:",
            )
            self.end_headers()
            self._body(body)
        elif url.path == "/api/options":
            self._json(self.app.options())
        elif url.path == "/api/demo_song.ogg":  # the page's live mode plays it beside the dancer
            from renderer.app.pipeline import demo_song

            with resources.as_file(demo_song()) as song:
                self._send_file(song, None, "audio/ogg")
        elif m := re.fullmatch(JOB_URL + r"/live\.mjpeg", url.path):
            job = self.app.jobs.get(m.group(1))
            if job is None or job.live is None:
                self._json({"error": "no such live session"}, HTTPStatus.NOT_FOUND)
            else:
                self._live_stream(job)
        elif m := re.fullmatch(JOB_URL, url.path):
            st = self.app.status(m.group(1))
            self._json(st) if st else self._json({"error": "no such job"}, HTTPStatus.NOT_FOUND)
        elif m := re.fullmatch(r"/api/jobs/([0-9a-f]{12})/(skeleton|video)\.mp4", url.path):
            job = self.app.jobs.get(m.group(1))
            path = getattr(job, m.group(2), None) if job else None
            if path is None or not path.is_file():
                self._json({"error": "no such video"}, HTTPStatus.NOT_FOUND)
            else:
                self._send_file(path, job.name if "download" in parse_qs(url.query) else None)
        else:
            self._json({"error": "not found"}, HTTPStatus.NOT_FOUND)

    def _live_stream(self, job) -> None:
        """A live job's frames as they are made: ``multipart/x-mixed-replace`` of JPEGs, the
        latest frame each time (a slow viewer skips frames rather than falling behind). The
        last viewer going away (a closed tab: a broken pipe, or the socket closed while
        waiting) stops the session, so the CPU is free."""
        from renderer.app.live_web import BOUNDARY

        view = job.live
        self.close_connection = True
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY}")
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        if self.command == "HEAD":
            return
        view.join()
        last = -1
        try:
            while True:
                try:
                    got = view.next_frame(last)
                except StopIteration:
                    self.wfile.write(f"--{BOUNDARY}--\r\n".encode())
                    break
                if got is None:
                    if self._client_gone():
                        break
                    continue
                last = got[0]
                self.wfile.write(view.part(*got))
        except OSError:  # broken pipe, reset, or silent past CLIENT_TIMEOUT: the viewer has gone
            pass
        finally:
            if view.leave() == 0 and not view.ended:
                self.app.cancel(job.id)

    def _client_gone(self) -> bool:
        """The client closed its side (readable with nothing to read)."""
        try:
            readable, _, _ = select.select([self.connection], [], [], 0)
            return bool(readable) and self.connection.recv(1, socket.MSG_PEEK) == b""
        except OSError:
            return True

    def _send_file(self, path: Path, download: str | None, ctype: str = "video/mp4") -> None:
        """The mp4 (or the demo song), with byte ranges (the browser's player seeks with them)."""
        size = path.stat().st_size
        start, end = 0, size - 1
        m = re.fullmatch(r"bytes=(\d*)-(\d*)", self.headers.get("Range", ""))
        if m and (m.group(1) or m.group(2)):
            if m.group(1):
                start, end = int(m.group(1)), min(int(m.group(2) or end), end)
            else:
                start = max(0, size - int(m.group(2)))
            if start > end:
                self.send_response(HTTPStatus.REQUESTED_RANGE_NOT_SATISFIABLE)
                self.send_header("Content-Range", f"bytes */{size}")
                self.end_headers()
                return
            self.send_response(HTTPStatus.PARTIAL_CONTENT)
            self.send_header("Content-Range", f"bytes {start}-{end}/{size}")
        else:
            self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", ctype)
        self.send_header("Accept-Ranges", "bytes")
        self.send_header("Content-Length", str(end - start + 1))
        if download:
            self.send_header("Content-Disposition", f'attachment; filename="{download}"')
        self.end_headers()
        if self.command == "HEAD":
            return
        with open(path, "rb") as f:
            f.seek(start)
            left = end - start + 1
            while left:
                chunk = f.read(min(left, 1 << 20))
                if not chunk:
                    break
                self.wfile.write(chunk)
                left -= len(chunk)

    def _discard(self, length: int) -> None:
        """Read a refused body away, so that the client gets the answer rather than a broken
        pipe; a body far over the limit is not read, the connection is closed instead."""
        self.close_connection = True
        if length <= 16 * self.app.max_upload:
            while length > 0:
                chunk = self.rfile.read(min(length, 1 << 20))
                if not chunk:
                    break
                length -= len(chunk)

    def do_DELETE(self) -> None:
        """``DELETE /api/jobs/ID``: cancel the job (the page's stop button)."""
        if self._refused(changes_state=True):
            return
        url = urlparse(self.path)
        if m := re.fullmatch(JOB_URL, url.path):
            self._cancel(m.group(1))
        else:
            self._json({"error": "not found"}, HTTPStatus.NOT_FOUND)

    def _cancel(self, job_id: str) -> None:
        st = self.app.cancel(job_id)
        self._json(st) if st else self._json({"error": "no such job"}, HTTPStatus.NOT_FOUND)

    def do_POST(self) -> None:
        url = urlparse(self.path)
        try:
            length = int(self.headers.get("Content-Length") or -1)
        except ValueError:
            length = -1
        if self._refused(changes_state=True, length=length):
            return
        try:
            if url.path in ("/api/jobs", "/api/live") and not self.headers.get("Content-Type", "").lower().startswith(
                "application/json"
            ):
                raise InputError(None, "job options must be sent as application/json")
            if url.path == "/api/upload":
                name = parse_qs(url.query).get("name", ["upload"])[0]
                if length > self.app.max_upload:
                    self._discard(length)
                uid = self.app.save_upload(name, length, self.rfile)
                self._json({"upload": uid})
            elif url.path in ("/api/jobs", "/api/live"):  # a video job, or a live session
                if not 0 < length <= 1 << 16:
                    raise InputError(None, "job options missing or too large")
                try:
                    options = json.loads(self.rfile.read(length))
                    assert isinstance(options, dict)
                except (ValueError, AssertionError):
                    raise InputError(None, "job options are not a JSON object") from None
                kind = "live" if url.path == "/api/live" else "video"
                self._json(self.app.status(self.app.submit(options, kind).id))
            elif m := re.fullmatch(JOB_URL + "/cancel", url.path):  # the same as DELETE on the job
                if length > 0:
                    self._discard(length)
                self._cancel(m.group(1))
            else:
                self._json({"error": "not found"}, HTTPStatus.NOT_FOUND)
        except Busy as err:
            if length > 0 and url.path == "/api/upload":
                self._discard(length)
            self._error(err, HTTPStatus.TOO_MANY_REQUESTS)
        except InputError as err:
            too_big = "limit" in str(err) and url.path == "/api/upload"
            self._error(err, HTTPStatus.REQUEST_ENTITY_TOO_LARGE if too_big else HTTPStatus.BAD_REQUEST)
        except OSError:  # the client went silent (CLIENT_TIMEOUT) or away: drop it, keep nothing
            self.close_connection = True


class Server(ThreadingHTTPServer):
    """At most MAX_CONNECTIONS open connections: slow clients cannot take every thread."""

    daemon_threads = True

    def __init__(self, address, handler, allowed_hosts=()):
        self.slots = threading.BoundedSemaphore(MAX_CONNECTIONS)
        self.allowed_hosts = set(allowed_hosts)
        super().__init__(address, handler)

    def process_request(self, request, client_address):
        if not self.slots.acquire(blocking=False):
            try:
                request.sendall(b"HTTP/1.0 503 Service Unavailable\r\nContent-Length: 0\r\n\r\n")
            except OSError:
                pass
            self.shutdown_request(request)
            return
        try:
            super().process_request(request, client_address)
        except BaseException:
            self.slots.release()
            raise

    def process_request_thread(self, request, client_address):
        try:
            super().process_request_thread(request, client_address)
        finally:
            self.slots.release()

    def handle_error(self, request, client_address):  # a broken connection: the log, not stderr
        log.debug("connection from %s failed", client_address, exc_info=True)


def make_server(
    host: str = "127.0.0.1",
    port: int = 7860,
    max_upload_mb: float = 200.0,
    workdir: str | os.PathLike | None = None,
    pipeline_factory=None,
    token: str | None = None,
    allow_hosts: tuple[str, ...] = (),
):
    """The HTTP server and its app (``server.serve_forever()``; port 0 picks a free one). Off
    loopback an access token is required (``token``, or a new random one: ``server.app.token``)."""
    try:
        loopback = ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = host == "localhost"
    work = Path(workdir) if workdir else Path(tempfile.mkdtemp(prefix="dance2video-web-"))
    app = App(work, max_upload_mb, pipeline_factory=pipeline_factory)
    app.loopback_only = loopback
    app.token = token if token is not None else (None if loopback else secrets.token_urlsafe(24))
    handler = type("BoundHandler", (Handler,), {"app": app})
    names = {host.lower(), socket.gethostname().lower(), socket.getfqdn().lower()} | {h.lower() for h in allow_hosts}
    try:
        server = Server((host, port), handler, names)
    except OSError as err:
        app.close()
        if not workdir:
            shutil.rmtree(work, ignore_errors=True)
        raise InputError(f"{host}:{port}", f"cannot listen there ({err.strerror or err})") from None
    server.app = app
    return server


def serve(
    host: str = "127.0.0.1", port: int = 7860, max_upload_mb: float = 200.0, allow_hosts: tuple[str, ...] = ()
) -> None:
    import signal

    from generator.contract.files import Interrupted

    server = make_server(host, port, max_upload_mb, allow_hosts=allow_hosts)

    def stop(signum, frame):  # SIGTERM ends it like Ctrl-C (status 143): uploads and videos are removed
        raise Interrupted(signum)

    signal.signal(signal.SIGTERM, stop)
    h, p = server.server_address[:2]
    shown = f"[{h}]" if ":" in h else h
    query = f"?token={server.app.token}" if server.app.token else ""
    print(f"{PROG}: serving on http://{shown}:{p}/{query} (Ctrl-C stops)", file=sys.stderr, flush=True)
    try:
        server.serve_forever()
    finally:
        server.server_close()
        server.app.close()
        shutil.rmtree(server.app.workdir, ignore_errors=True)
