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
DNS rebinding sends its own name and is refused).
"""
from __future__ import annotations

import ipaddress
import json
import logging
import os
import re
import shutil
import sys
import tempfile
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from pathlib import Path
from urllib.parse import parse_qs, urlparse

from generator.contract.errors import InputError

from renderer.app.web_jobs import PROG, App

log = logging.getLogger("dance2video.web")
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
JOB_URL = r"/api/jobs/([0-9a-f]{12})"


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


class Handler(BaseHTTPRequestHandler):
    app: App = None
    server_version = "dance2video"

    def log_message(self, fmt, *args):   # one quiet line a request, on the server's log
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

    def _refusal(self, changes_state: bool) -> str | None:
        """Why a request from somewhere else than the page is refused (None: it is not): a
        foreign ``Host`` while served on loopback; for a change of state, an ``Origin`` that
        is not this server."""
        host = self.headers.get("Host", "")
        if self.app.loopback_only and not _is_loopback_name(_host_name(host)):
            return f"this server answers only to this machine's own names, not to Host {host!r}"
        origin = self.headers.get("Origin")
        if changes_state and origin is not None and urlparse(origin).netloc.lower() != host.strip().lower():
            return f"a request from another page ({origin}) cannot change anything here"
        return None

    def _refused(self, changes_state: bool, length: int = 0) -> bool:
        """Answer 403 (and True) to a refused request, its body read away first."""
        why = self._refusal(changes_state)
        if why is None:
            return False
        if length > 0:
            self._discard(length)
        self.close_connection = True
        self._json({"error": f"{PROG}: error: {why}"}, HTTPStatus.FORBIDDEN)
        return True

    def do_HEAD(self) -> None:
        self.do_GET()

    def _error(self, err: InputError, status=HTTPStatus.BAD_REQUEST) -> None:
        self._json({"error": f"{PROG}: error: {err}"}, status)

    def do_GET(self) -> None:
        if self._refused(changes_state=False):
            return
        url = urlparse(self.path)
        if url.path in ("/", "/index.html"):
            body = (resources.files("renderer") / "assets" / "web.html").read_bytes()
            self.send_response(HTTPStatus.OK)
            self.send_header("Content-Type", "text/html; charset=utf-8")
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Content-Security-Policy", "default-src 'self'; style-src 'self' 'unsafe-inline'; "
                                                        "script-src 'self' 'unsafe-inline'; media-src 'self' blob:")
            self.end_headers()
            self._body(body)
        elif url.path == "/api/options":
            self._json(self.app.options())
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

    def _send_file(self, path: Path, download: str | None) -> None:
        """The mp4, with byte ranges (the browser's player seeks with them)."""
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
        self.send_header("Content-Type", "video/mp4")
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
            if url.path == "/api/upload":
                name = parse_qs(url.query).get("name", ["upload"])[0]
                if length > self.app.max_upload:
                    self._discard(length)
                uid = self.app.save_upload(name, length, self.rfile)
                self._json({"upload": uid})
            elif url.path == "/api/jobs":
                if not 0 < length <= 1 << 16:
                    raise InputError(None, "job options missing or too large")
                try:
                    options = json.loads(self.rfile.read(length))
                    assert isinstance(options, dict)
                except (ValueError, AssertionError):
                    raise InputError(None, "job options are not a JSON object") from None
                self._json(self.app.status(self.app.submit(options).id))
            elif m := re.fullmatch(JOB_URL + "/cancel", url.path):   # the same as DELETE on the job
                if length > 0:
                    self._discard(length)
                self._cancel(m.group(1))
            else:
                self._json({"error": "not found"}, HTTPStatus.NOT_FOUND)
        except InputError as err:
            too_big = "limit" in str(err) and url.path == "/api/upload"
            self._error(err, HTTPStatus.REQUEST_ENTITY_TOO_LARGE if too_big else HTTPStatus.BAD_REQUEST)


def make_server(host: str = "127.0.0.1", port: int = 7860, max_upload_mb: float = 200.0,
                workdir: str | os.PathLike | None = None, pipeline_factory=None):
    """The HTTP server and its app (``server.serve_forever()``; port 0 picks a free one)."""
    try:
        loopback = ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = host == "localhost"
    work = Path(workdir) if workdir else Path(tempfile.mkdtemp(prefix="dance2video-web-"))
    app = App(work, max_upload_mb, allow_local_files=loopback, pipeline_factory=pipeline_factory)
    app.loopback_only = loopback
    handler = type("BoundHandler", (Handler,), {"app": app})
    try:
        server = ThreadingHTTPServer((host, port), handler)
    except OSError as err:
        app.close()
        if not workdir:
            shutil.rmtree(work, ignore_errors=True)
        raise InputError(f"{host}:{port}", f"cannot listen there ({err.strerror or err})") from None
    server.daemon_threads = True
    server.app = app
    return server


def serve(host: str = "127.0.0.1", port: int = 7860, max_upload_mb: float = 200.0) -> None:
    import signal
    server = make_server(host, port, max_upload_mb)

    def stop(signum, frame):   # SIGTERM ends it like Ctrl-C: the uploads and videos are removed
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, stop)
    h, p = server.server_address[:2]
    print(f"{PROG}: serving on http://{h}:{p}/ (Ctrl-C stops)", file=sys.stderr, flush=True)
    try:
        server.serve_forever()
    finally:
        server.server_close()
        server.app.close()
        shutil.rmtree(server.app.workdir, ignore_errors=True)
