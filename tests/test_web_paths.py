"""The page serves its own routes only: GETs (and HEADs) of files elsewhere on the machine,
by '..', absolute, percent-encoded, doubled-slash or symlinked paths, get 400/403/404 and none
of the file's bytes."""

from __future__ import annotations

import http.client
import os
import threading
from importlib import resources
from pathlib import Path

import pytest

from renderer.app.web import make_server

SECRET = b"dance2video-test-secret-7f3a"


@pytest.fixture
def server(tmp_path):
    srv = make_server("127.0.0.1", 0, max_upload_mb=1.0, workdir=tmp_path / "work")
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    yield srv.server_address[1]
    srv.shutdown()
    srv.server_close()
    srv.app.close()


def _raw(port: int, path: str, method: str = "GET") -> tuple[int, bytes]:
    """One request with ``path`` sent as is (http.client does not normalise it)."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    try:
        conn.putrequest(method, path, skip_host=True, skip_accept_encoding=True)
        conn.putheader("Host", f"127.0.0.1:{port}")
        conn.endheaders()
        r = conn.getresponse()
        return r.status, r.read()
    finally:
        conn.close()


def _encoded(path: str) -> str:
    return "".join(f"%{ord(c):02X}" if c in "./" else c for c in path)


def test_no_path_reaches_a_file_outside_the_page(server, tmp_path):
    secret = tmp_path / "secret.txt"
    secret.write_bytes(SECRET)
    link = tmp_path / "work" / "link.txt"
    link.parent.mkdir(exist_ok=True)
    os.symlink(secret, link)
    assets = Path(str(resources.files("renderer") / "assets"))
    up = os.path.relpath(secret, assets)
    up_link = os.path.relpath(link, assets)
    deep = "/.." * 12
    paths = [
        f"/{up}",
        f"/{up_link}",
        f"/static/{up}",
        f"/api/{up}",
        f"/api/jobs/{up}",
        f"//{secret}",
        f"/{secret}",
        str(secret),
        f"{deep}{secret}",
        f"/{_encoded(up)}",
        f"/%2e%2e/%2e%2e/{up}",
        f"/{up.replace('/', '%2f')}",
        f"/..%5c..%5c{up}",
        f"/{up}?download=1",
        f"/./{up}",
        f"/{up}%00.mp4",
        f"{deep}/etc/passwd",
        f"/{_encoded(deep[1:])}/etc/passwd",
    ]
    for method in ("GET", "HEAD"):
        for path in paths:
            status, body = _raw(server, path, method)
            assert status in (400, 403, 404), f"{method} {path} -> {status}"
            assert SECRET not in body and b"root:" not in body, f"{method} {path} returned the file"
