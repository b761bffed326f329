"""`dance2video serve`: the page in a real headless Chromium (Debian's, driven by Selenium
through Debian's chromedriver: no browser download), and the server's rules without one."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import time
import http.client
import urllib.parse
from pathlib import Path

import numpy as np
import pytest

from generator.contract.errors import InputError
from renderer.app.web import make_server

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"


def _song(path: Path, seconds=4.0, sr=44100):
    import soundfile as sf
    t = np.arange(int(seconds * sr)) / sr
    beat = (np.sin(2 * np.pi * 2 * t) > 0.6).astype(np.float32)          # 120 BPM pulses
    left = 0.3 * np.sin(2 * np.pi * 220 * t) * (0.3 + beat)
    right = 0.2 * np.sin(2 * np.pi * 330 * t) * (0.3 + beat)
    sf.write(str(path), np.stack([left, right], 1).astype(np.float32), sr)
    return path


@pytest.fixture
def server(tmp_path, request):
    factory = getattr(request, "param", None)
    srv = make_server("127.0.0.1", 0, max_upload_mb=1.0, workdir=tmp_path / "work", pipeline_factory=factory)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    yield srv, f"http://127.0.0.1:{srv.server_address[1]}"
    srv.shutdown()
    srv.server_close()
    srv.app.close()


def _http(url, method="GET", data: bytes | None = None, headers: dict | None = None):
    """(status, headers, body) of one request to the server under test; loopback only."""
    u = urllib.parse.urlsplit(url)
    assert u.hostname == "127.0.0.1", f"tests talk to this machine only, not {u.hostname}"
    conn = http.client.HTTPConnection(u.hostname, u.port, timeout=60)
    try:
        conn.request(method, u.path + (f"?{u.query}" if u.query else ""), body=data, headers=headers or {})
        r = conn.getresponse()
        return r.status, r.headers, r.read()
    finally:
        conn.close()


def _post(url, data: bytes, ctype="application/octet-stream"):
    status, _, body = _http(url, "POST", data, {"Content-Type": ctype})
    return status, json.loads(body)


def _wait_state(base, job_id, states, timeout=60.0):
    end = time.time() + timeout
    while time.time() < end:
        s = json.loads(_http(f"{base}/api/jobs/{job_id}")[2])
        if s["state"] in states:
            return s
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} never reached {states}: {s}")


def test_binds_to_loopback_by_default():
    import argparse
    import inspect

    from renderer.app.commands import serve
    p = argparse.ArgumentParser()
    serve.add_arguments(p)
    args = p.parse_args([])
    assert (args.host, args.port) == ("127.0.0.1", 7860)
    assert inspect.signature(make_server).parameters["host"].default == "127.0.0.1"


def test_upload_limit_gives_one_line_error_and_keeps_nothing(server):
    srv, base = server
    status, body = _post(f"{base}/api/upload?name=big.wav", b"\0" * 1_200_000)    # limit 1 MB
    assert status == 413 and body["error"] == \
        "dance2video: error: big.wav: upload is larger than the 1 MB limit (1.2 MB)"
    assert list((srv.app.workdir / "uploads").iterdir()) == []
    status, body = _post(f"{base}/api/upload?name=../../evil.wav", b"x" * 10)
    assert status == 200
    (path, _), = srv.app.uploads.values()
    assert path.parent.parent == srv.app.workdir / "uploads" and path.name == "evil.wav"


class _HeldPipeline:
    """A stand-in pipeline whose dance waits for the test, then fails like bad input."""
    styles = ["popping"]
    started, release = threading.Event(), threading.Event()

    def __init__(self, *args):
        pass

    def generate(self, music, style, seed, timings):
        type(self).started.set()
        assert type(self).release.wait(30)
        raise InputError(music.source, "stand-in failure")


@pytest.mark.parametrize("server", [_HeldPipeline], indirect=True)
def test_jobs_run_one_at_a_time_and_uploads_are_deleted(server, tmp_path):
    srv, base = server
    _HeldPipeline.started.clear()
    _HeldPipeline.release.clear()
    ids = []
    for name in ("a.wav", "b.wav"):
        _, up = _post(f"{base}/api/upload?name={name}", _song(tmp_path / name, 1.0, 8000).read_bytes())
        status, job = _post(f"{base}/api/jobs", json.dumps({"music": up["upload"], "style": "popping"}).encode(),
                            "application/json")
        assert status == 200, job
        ids.append(job["id"])
    assert _HeldPipeline.started.wait(30)
    first = _wait_state(base, ids[0], ("running",))
    second = _wait_state(base, ids[1], ("queued",))
    assert first["stage"] == "features" and second["ahead"] == 1    # the second waits its turn
    _HeldPipeline.release.set()
    for job_id, name in zip(ids, ("a.wav", "b.wav")):
        s = _wait_state(base, job_id, ("error", "done"))
        assert s["error"] == f"dance2video: error: {name}: stand-in failure"
    assert list((srv.app.workdir / "uploads").iterdir()) == []      # deleted when the job ended


def test_option_errors_are_one_line_and_name_the_uploaded_file(server, tmp_path):
    srv, base = server
    _, song = _post(f"{base}/api/upload?name=song.wav", _song(tmp_path / "s.wav", 1.5, 8000).read_bytes())
    _, bad_weights = _post(f"{base}/api/upload?name=my_dancer.safetensors", b"not weights" * 50)

    def job(**options):
        return _post(f"{base}/api/jobs", json.dumps(options).encode(), "application/json")
    for options, error in [
        ({}, "choose a song to upload or the demo song"),
        ({"music": "demo", "style_mode": "mix", "mix": {"popping": 0, "anime": 0}}, "style mix has no positive weight"),
        ({"music": "demo", "style_mode": "reference"}, "choose a reference clip"),
        ({"music": "demo", "size": 4000}, "size must be between 16 and 2048 pixels, got 4000"),
        ({"music": "demo", "dancer": "upload_all"}, "unknown dancer 'upload_all'"),
    ]:
        status, body = job(**options)
        assert status == 400 and body["error"].startswith(f"dance2video: error: {error}"), body
    status, body = job(music=song["upload"], dancer="upload", dancer_upload=bad_weights["upload"])
    assert status == 200
    s = _wait_state(base, body["id"], ("error", "done"), timeout=120)
    assert s["error"].startswith("dance2video: error: my_dancer.safetensors: ") and "\n" not in s["error"], s
    assert str(srv.app.workdir) not in s["error"]
    assert srv.app._style_of({"style_mode": "mix", "mix": {"popping": 0.7, "locking": 0.3, "anime": 0}}) == \
        "popping:0.7,locking:0.3"


@pytest.mark.slow
def test_reference_clip_job_with_preview_and_size(server, tmp_path):
    """A style from an uploaded pose clip, the skeleton preview drawn over the dancer, 64 px."""
    import av

    from generator import DanceGenerator, load_music, music_features
    srv, base = server
    song = _song(tmp_path / "s.wav", 1.5)
    clip = DanceGenerator.from_pretrained().generate(music_features(load_music(song)), style="anime", seed=3)
    clip.save(tmp_path / "ref.npz")
    _, up_song = _post(f"{base}/api/upload?name=s.wav", song.read_bytes())
    _, up_ref = _post(f"{base}/api/upload?name=ref.npz", (tmp_path / "ref.npz").read_bytes())
    status, body = _post(f"{base}/api/jobs", json.dumps({
        "music": up_song["upload"], "style_mode": "reference", "reference": up_ref["upload"],
        "preview": "skeleton", "size": 64, "seed": 1}).encode(), "application/json")
    assert status == 200, body
    s = _wait_state(base, body["id"], ("error", "done"), timeout=240)
    assert s["state"] == "done" and s["progress"] == 1.0, s
    with av.open(str(srv.app.jobs[body["id"]].video)) as c:
        v, a = c.streams.video[0], c.streams.audio[0]
        assert (v.width, v.height, a.channels, a.rate) == (64, 64, 2, 44100)
        assert float(c.duration) / 1e6 == pytest.approx(1.5, abs=0.1)
    assert list((srv.app.workdir / "uploads").iterdir()) == []


def _cli_error_line(tmp_path, name: str, data: bytes) -> str:
    """What `dance2video features` prints for the same file."""
    folder = tmp_path / "cli"
    folder.mkdir()
    (folder / name).write_bytes(data)
    out = subprocess.run([sys.executable, "-m", "renderer.app.cli", "features", name, "-o", "f.npz"], cwd=folder,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    return out.stderr.strip()


def _browser(tmp_path):
    missing = [p for p in (CHROMIUM, CHROMEDRIVER) if not shutil.which(p)]
    try:
        from selenium import webdriver
    except ImportError:
        missing.append("selenium (the test extra)")
    if missing:
        reason = "browser test needs " + ", ".join(missing) + " (.ci/run installs them)"
        if os.environ.get("CI"):
            pytest.fail(reason)      # CI has them all: a skip there would hide a broken install
        pytest.skip(reason)
    from selenium.webdriver.chrome.service import Service
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--autoplay-policy=no-user-gesture-required", "--window-size=1280,900",
                 f"--user-data-dir={tmp_path / 'chromium-profile'}"):
        opts.add_argument(flag)
    opts.set_capability("goog:loggingPrefs", {"performance": "ALL"})
    return webdriver.Chrome(options=opts, service=Service(CHROMEDRIVER))


def _requested_urls(driver) -> set[str]:
    urls = set()
    for entry in driver.get_log("performance"):
        msg = json.loads(entry["message"])["message"]
        if msg.get("method") == "Network.requestWillBeSent":
            urls.add(msg["params"]["request"]["url"])
    return urls


@pytest.mark.slow
def test_page_makes_a_video_in_a_real_browser(server, tmp_path):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait
    srv, base = server
    srv.app.max_upload = 50_000_000
    song = _song(tmp_path / "song4.wav")
    driver = _browser(tmp_path)
    try:
        wait = WebDriverWait(driver, 240, poll_frequency=0.1)
        driver.get(base + "/")
        wait.until(lambda d: len(d.find_elements(By.CSS_SELECTOR, "#style option")) == 3)
        driver.find_element(By.ID, "music").send_keys(str(song))
        driver.find_element(By.CSS_SELECTOR, "#style option[value=locking]").click()
        driver.find_element(By.ID, "go").click()
        # The skeleton preview comes first, while the frames are still being rendered.
        wait.until(lambda d: d.find_element(By.ID, "skeleton").get_attribute("src"))
        assert not driver.find_element(By.ID, "result").get_attribute("src")
        wait.until(lambda d: d.execute_script("return document.getElementById('result').readyState") >= 1
                   or d.find_element(By.ID, "error").text)
        assert driver.find_element(By.ID, "error").text == ""
        duration = driver.execute_script("return document.getElementById('result').duration")
        assert duration == pytest.approx(4.0, abs=0.1)
        played = driver.execute_async_script("""
            const done = arguments[arguments.length - 1], v = document.getElementById('result');
            v.muted = true;
            v.play().then(() => setTimeout(() => done([v.currentTime, v.paused, v.videoWidth, null]), 1200),
                          (e) => done([0, true, 0, String(e)]));""")
        assert played[3] is None and played[0] > 0.5 and not played[1] and played[2] == 256, played
        assert driver.find_element(By.ID, "status").text == "done"
        assert float(driver.find_element(By.ID, "bar").get_attribute("value")) == 1.0
        href = driver.find_element(By.ID, "download").get_attribute("href")
        status, headers, body = _http(href)
        assert status == 200 and headers["Content-Disposition"] == 'attachment; filename="dance2video_song4.mp4"'
        assert body[4:8] == b"ftyp"
        driver.execute_script("window.scrollTo(0, 0)")
        # The page as a person sees it: docs/img/web.png when asked for (DANCE2VIDEO_SCREENSHOT=1),
        # so that a test run does not rewrite a tracked file; a PNG in any case.
        shot = ROOT / "docs" / "img" / "web.png" if os.environ.get("DANCE2VIDEO_SCREENSHOT") else tmp_path / "web.png"
        assert driver.save_screenshot(str(shot)) and shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert list((srv.app.workdir / "uploads").iterdir()) == []

        # A bad file: the CLI's one-line message, on the page.
        bad = tmp_path / "bad.mp3"
        bad.write_bytes(b"this is not audio\n" * 200)
        expected = _cli_error_line(tmp_path, "bad.mp3", bad.read_bytes())
        assert expected.startswith("dance2video: error: bad.mp3: ") and "\n" not in expected
        driver.find_element(By.ID, "music").clear()
        driver.find_element(By.ID, "music").send_keys(str(bad))
        driver.find_element(By.ID, "go").click()
        wait.until(lambda d: d.find_element(By.ID, "error").text)
        assert driver.find_element(By.ID, "error").text == expected
        # Nothing was fetched from anywhere but the page's own server.
        # (chrome:// URLs are the browser's own UI, inside the binary.)
        outside = {u for u in _requested_urls(driver) if u.split(":")[0] in ("http", "https", "ws", "wss")
                   and not u.startswith(base + "/")}
        assert outside == set()
    finally:
        driver.quit()


def test_serve_command_prints_its_address_and_refuses_a_busy_port():
    import socket
    import tempfile
    before = set(Path(tempfile.gettempdir()).glob("dance2video-web-*"))
    proc = subprocess.Popen([sys.executable, "-m", "renderer.app.cli", "serve", "--port", "0"],
                            stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stderr.readline()
        assert line.startswith("dance2video: serving on http://127.0.0.1:"), line
        base = line.split()[3].rstrip("/")
        page = _http(base + "/")[2].decode()
        assert "<title>dance2video</title>" in page and "http" not in page.split("<script>")[1]
    finally:
        proc.terminate()
        proc.wait(30)
    assert proc.returncode == 0
    assert set(Path(tempfile.gettempdir()).glob("dance2video-web-*")) == before    # its files went with it
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        out = subprocess.run([sys.executable, "-m", "renderer.app.cli", "serve", "--port", str(port)],
                             capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert out.stderr.strip() == f"dance2video: error: 127.0.0.1:{port}: cannot listen there (Address already in use)"
    assert set(Path(tempfile.gettempdir()).glob("dance2video-web-*")) == before
