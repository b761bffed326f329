"""Issue #32's page defects without a browser: served off loopback the page answers only
allowed Host names and callers with its access token; a change of state needs a JSON or
octet-stream body from the page itself; styles and dancers are listed names or uploads, never
paths on this machine; the queue and the waiting uploads are capped (429); a slow client is
dropped."""

from __future__ import annotations

import http.client
import json
import socket
import threading
import time

import pytest

from generator.contract.errors import InputError
from renderer.app.web import TOKEN_COOKIE, make_server
from renderer.app.web_jobs import MAX_PENDING_UPLOADS, MAX_WAITING


class _HeldPipeline:
    """Every job waits until the test releases it (nothing renders)."""

    styles = ["hiphop", "jazz"]
    release = threading.Event()
    seen_styles: list = []

    def __init__(self, *args):
        pass

    def generate(self, music, style, seed, timings):
        type(self).seen_styles.append(style)
        type(self).release.wait(30)
        raise InputError(None, "stand-in failure")


def _serve(tmp_path, host="127.0.0.1", **kw):
    srv = make_server(host, 0, max_upload_mb=1.0, workdir=tmp_path / "work", pipeline_factory=_HeldPipeline, **kw)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    return srv


@pytest.fixture
def loopback(tmp_path):
    _HeldPipeline.release.clear()
    _HeldPipeline.seen_styles.clear()
    srv = _serve(tmp_path)
    yield srv, srv.server_address[1]
    _HeldPipeline.release.set()
    srv.shutdown()
    srv.server_close()
    srv.app.close()


@pytest.fixture
def network(tmp_path):
    """Served on every address (as with --host 0.0.0.0), reached here through 127.0.0.1."""
    _HeldPipeline.release.clear()
    srv = _serve(tmp_path, "0.0.0.0", token="s3cret-token")
    yield srv, srv.server_address[1]
    _HeldPipeline.release.set()
    srv.shutdown()
    srv.server_close()
    srv.app.close()


def _request(port, method, path, body: bytes | None = None, headers: dict | None = None):
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    try:
        conn.request(method, path, body=body, headers=headers or {})
        r = conn.getresponse()
        return r.status, r.headers, r.read()
    finally:
        conn.close()


def _json_post(port, path, obj, headers=None):
    status, _, body = _request(
        port, "POST", path, json.dumps(obj).encode(), dict({"Content-Type": "application/json"}, **(headers or {}))
    )
    return status, json.loads(body)


# --- 1. Host allow-list and the access token off loopback -------------------------------------


def test_off_loopback_the_token_is_required_and_foreign_hosts_refused(network):
    srv, port = network
    local = {"Host": f"127.0.0.1:{port}"}
    assert _request(port, "GET", "/api/options", headers=local)[0] == 401
    assert _request(port, "GET", "/", headers=local)[0] == 401
    assert _request(port, "GET", "/?token=wrong", headers=local)[0] == 401
    status, headers, _ = _request(port, "GET", "/?token=s3cret-token", headers=local)
    assert status == 303 and headers["Location"] == "/"  # the token leaves the address bar ...
    cookie = headers["Set-Cookie"].split(";")[0]
    assert cookie == f"{TOKEN_COOKIE}=s3cret-token" and "HttpOnly" in headers["Set-Cookie"]
    status, _, page = _request(port, "GET", "/", headers=dict(local, Cookie=cookie))  # ... for a cookie
    assert status == 200 and b"<title>dance2video</title>" in page
    assert (
        _request(port, "GET", "/api/options", headers=dict(local, **{"X-Dance2video-Token": "s3cret-token"}))[0] == 200
    )
    # DNS rebinding: even with the token, another site's name is refused; an IP address is not a name.
    for host in (f"evil.example:{port}", f"attacker.localhost.evil.example:{port}"):
        assert _request(port, "GET", "/api/options", headers={"Host": host, "Cookie": cookie})[0] == 403, host
    assert _request(port, "GET", "/api/options", headers={"Host": f"10.1.2.3:{port}", "Cookie": cookie})[0] == 200
    status, job = _json_post(port, "/api/jobs", {"music": "demo"}, dict(local, Cookie=cookie))
    assert status == 200, job
    assert _json_post(port, "/api/jobs", {"music": "demo"}, local)[0] == 401


def test_loopback_needs_no_token_but_refuses_foreign_hosts(loopback):
    srv, port = loopback
    assert srv.app.token is None
    assert _request(port, "GET", "/api/options", headers={"Host": f"127.0.0.1:{port}"})[0] == 200
    assert _request(port, "GET", "/api/options", headers={"Host": f"10.1.2.3:{port}"})[0] == 403
    assert _request(port, "GET", "/api/options", headers={"Host": f"rebind.example:{port}"})[0] == 403


def test_serve_off_loopback_prints_an_address_with_the_token(tmp_path):
    srv = make_server("0.0.0.0", 0, workdir=tmp_path / "w", pipeline_factory=_HeldPipeline)
    try:
        assert srv.app.token and len(srv.app.token) >= 24
        other = make_server("0.0.0.0", 0, workdir=tmp_path / "w2", pipeline_factory=_HeldPipeline)
        assert other.app.token != srv.app.token  # a new one each start
        other.server_close()
        other.app.close()
    finally:
        srv.server_close()
        srv.app.close()


# --- 2. cross-site requests ---------------------------------------------------------------------


def test_a_cross_site_form_or_text_body_starts_nothing(loopback):
    srv, port = loopback
    host = {"Host": f"127.0.0.1:{port}"}
    for ctype in ("text/plain", "application/x-www-form-urlencoded", "multipart/form-data; boundary=x", None):
        headers = dict(host, **({"Content-Type": ctype} if ctype else {}))
        status, _, body = _request(port, "POST", "/api/jobs", b'{"music": "demo"}', headers)
        assert status == 403 and b"error" in body, (ctype, status)
        assert _request(port, "POST", "/api/upload?name=a.wav", b"RIFF", headers)[0] == 403, ctype
    status, _ = _json_post(port, "/api/jobs", {"music": "demo"}, dict(host, **{"Sec-Fetch-Site": "cross-site"}))
    assert status == 403
    assert srv.app.jobs == {} and srv.app.uploads == {}
    status, job = _json_post(port, "/api/jobs", {"music": "demo"}, host)  # the page itself
    assert status == 200, job


# --- 3. no server paths from the page --------------------------------------------------------------


def test_style_and_dancer_are_names_or_uploads_never_paths(loopback, tmp_path):
    from generator.contract.poses import PoseSequence
    import numpy as np

    srv, port = loopback
    ref = tmp_path / "private_clip.npz"
    PoseSequence(np.full((40, 21, 2), 100, np.float32), None, 30.0).save(ref)
    weights = tmp_path / "private.safetensors"
    weights.write_bytes(b"x")
    for options, error in [
        ({"style": str(ref)}, "unknown style"),
        ({"style": "/etc/passwd"}, "unknown style"),
        ({"style": "../../private_clip.npz"}, "unknown style"),
        ({"style_mode": "mix", "mix": {str(ref): 1}}, "unknown style"),
        ({"style_mode": "reference", "reference": str(ref)}, "no such upload"),
        ({"dancer": "local", "dancer_path": str(weights)}, "unknown dancer"),
        ({"dancer": str(weights)}, "unknown dancer"),
        ({"dancer": "upload", "dancer_upload": str(weights)}, "no such upload"),
    ]:
        status, body = _json_post(port, "/api/jobs", dict({"music": "demo"}, **options))
        assert status == 400 and error in body["error"] and "\n" not in body["error"], (options, body)
    assert srv.app.jobs == {} and _HeldPipeline.seen_styles == []
    status, body = _json_post(port, "/api/jobs", {"music": "demo", "style": "locking"})  # an old name
    assert status == 200, body


# --- 4. bounded queue, uploads and slow clients --------------------------------------------------


def test_queue_and_waiting_uploads_are_capped(loopback):
    srv, port = loopback
    for i in range(MAX_WAITING):
        status, body = _json_post(port, "/api/jobs", {"music": "demo"})
        assert status == 200, (i, body)
    status, body = _json_post(port, "/api/jobs", {"music": "demo"})
    assert status == 429 and "waiting already" in body["error"], body
    assert len(srv.app.jobs) == MAX_WAITING
    octet = {"Content-Type": "application/octet-stream"}
    for i in range(MAX_PENDING_UPLOADS):
        assert _request(port, "POST", f"/api/upload?name={i}.wav", b"RIFF" * 10, octet)[0] == 200, i
    status, _, body = _request(port, "POST", "/api/upload?name=more.wav", b"RIFF" * 10, octet)
    assert status == 429 and "uploads are waiting" in json.loads(body)["error"]
    assert len(list((srv.app.workdir / "uploads").iterdir())) == MAX_PENDING_UPLOADS
    status, _, body = _request(port, "POST", "/api/upload?name=big.wav", b"\0" * 1_100_000, octet)
    assert status in (413, 429)
    # Cancelling the waiting jobs makes room again.
    for job_id in list(srv.app.jobs):
        assert _request(port, "DELETE", f"/api/jobs/{job_id}")[0] == 200
    _HeldPipeline.release.set()
    end = time.time() + 30
    while any(j.state not in ("cancelled", "error", "done") for j in srv.app.jobs.values()) and time.time() < end:
        time.sleep(0.05)
    assert _json_post(port, "/api/jobs", {"music": "demo"})[0] == 200


def test_a_silent_client_is_dropped(loopback):
    srv, port = loopback
    srv.RequestHandlerClass.timeout = 0.5  # CLIENT_TIMEOUT, shortened for the test
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(
            b"POST /api/upload?name=a.wav HTTP/1.1\r\nHost: 127.0.0.1\r\n"
            b"Content-Type: application/octet-stream\r\nContent-Length: 100000\r\n\r\nRIFF"
        )
        started = time.time()
        data = s.recv(1000)
        while data:
            data = s.recv(1000)
        assert time.time() - started < 8  # the server hung up on it
    assert list((srv.app.workdir / "uploads").iterdir()) == []  # and kept nothing of it
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(b"GET /api/opt")  # half a request line, then silence
        started = time.time()
        assert s.recv(1000) == b""  # closed, not waited on
        assert time.time() - started < 8
