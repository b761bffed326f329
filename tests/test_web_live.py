"""The page's live mode (issue #36, item 5): a live session started from the page streams the
dancer as it is made, paced to the song's clock; a stop or a closed tab ends it and frees the
CPU; it answers only the page itself (Host, Origin, JSON) and counts against the job cap; a
bad song is refused at the start with one line. One real headless Chromium screenshot (slow)."""

from __future__ import annotations

import http.client
import json
import threading
import time

import pytest

from generator.contract.errors import InputError
from renderer.app.web import make_server
from renderer.app.web_jobs import MAX_WAITING
from test_web import _browser, _song

FPS = 30


def _serve(workdir, factory=None):
    srv = make_server("127.0.0.1", 0, max_upload_mb=5.0, workdir=workdir, pipeline_factory=factory)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    return srv, srv.server_address[1]


def _stop(srv):
    srv.shutdown()
    srv.server_close()
    srv.app.close()


def _request(port, method, path, body=None, headers=None):
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
    try:
        conn.request(method, path, body=body, headers=headers or {})
        r = conn.getresponse()
        return r.status, json.loads(r.read() or b"null")
    finally:
        conn.close()


def _upload(port, path):
    status, body = _request(
        port, "POST", f"/api/upload?name={path.name}", path.read_bytes(), {"Content-Type": "application/octet-stream"}
    )
    assert status == 200, body
    return body["upload"]


def _start(port, options, headers=None):
    return _request(
        port,
        "POST",
        "/api/live",
        json.dumps(options).encode(),
        dict({"Content-Type": "application/json"}, **(headers or {})),
    )


def _wait(srv, job_id, states, timeout=30.0):
    end = time.time() + timeout
    while (s := srv.app.status(job_id))["state"] not in states and time.time() < end:
        time.sleep(0.05)
    return s


class _Viewer(threading.Thread):
    """Reads a live stream as the page does: (arrival time, frame index, latency) per part."""

    def __init__(self, port, path):
        super().__init__(daemon=True)
        self.conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
        self.conn.request("GET", path)
        self.response = self.conn.getresponse()
        self.parts: list[tuple[float, int, float]] = []
        self.ended = False
        self.start()

    def run(self):
        fp = self.response.fp
        try:
            while line := fp.readline():
                if line.startswith(b"--frame--"):
                    self.ended = True
                    return
                if not line.startswith(b"--frame"):
                    continue
                headers = {}
                while head := fp.readline().strip():
                    key, _, value = head.decode().partition(":")
                    headers[key.lower()] = value.strip()
                jpeg = fp.read(int(headers["content-length"]))
                assert jpeg[:2] == b"\xff\xd8"
                self.parts.append((time.perf_counter(), int(headers["x-frame"]), float(headers["x-latency"])))
        except (OSError, ValueError):  # the test closed the connection
            return

    def wait_frames(self, n, timeout=60.0):
        end = time.time() + timeout
        while len(self.parts) < n and time.time() < end:
            time.sleep(0.02)
        assert len(self.parts) >= n, f"{len(self.parts)} frames in {timeout} s"

    def index_at(self, t):
        return max(i for when, i, _ in self.parts if when <= t)


def _live_threads():
    return [t.name for t in threading.enumerate() if t.name.startswith("live-") and t.is_alive()]


# --- the real dancer -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def real(tmp_path_factory):
    """One server with the shipped models, loaded once for the module."""
    srv, port = _serve(tmp_path_factory.mktemp("live") / "work")
    srv.app.styles()
    yield srv, port, tmp_path_factory.mktemp("songs")
    _stop(srv)


def test_frames_are_paced_to_the_song_and_stop_ends_the_session(real):
    srv, port, songs = real
    status, job = _start(port, {"music": _upload(port, _song(songs / "paced.wav", 4.0))})
    assert status == 200 and job["kind"] == "live" and job["live"]["stream"].endswith("/live.mjpeg"), job
    viewer = _Viewer(port, job["live"]["stream"])
    assert viewer.response.getheader("Content-Type") == "multipart/x-mixed-replace; boundary=frame"
    viewer.wait_frames(1)
    first_at, first = viewer.parts[0][0], viewer.parts[0][1]
    time.sleep(2.2)
    # Frames are made at the song's pace: 2 s of it, 60 frames (the index counts every frame
    # made, also those a viewer skipped); no burst ahead of the music, no lag growing behind it.
    made = viewer.index_at(first_at + 2.0) - first
    assert 60 - 8 <= made <= 60 + 8, made
    latencies = [lat for _, _, lat in viewer.parts]
    assert 0 < sorted(latencies)[len(latencies) // 2] < 1.0, latencies
    assert _live_threads(), "the session runs on its own threads"
    # Stop: the session ends at its next frame, its stream closes, its threads are gone.
    status, body = _request(port, "DELETE", f"/api/jobs/{job['id']}")
    assert status == 200, body
    assert _wait(srv, job["id"], ("cancelled", "done", "error"))["state"] == "cancelled"
    viewer.join(5)
    assert viewer.ended and not viewer.is_alive()
    seen = len(viewer.parts)
    end = time.time() + 5
    while _live_threads() and time.time() < end:
        time.sleep(0.05)
    assert _live_threads() == []
    time.sleep(0.3)
    assert len(viewer.parts) == seen and srv.app.jobs[job["id"]].live.index < 4 * FPS
    assert list((srv.app.workdir / "uploads").iterdir()) == []


def test_a_closed_tab_ends_the_session(real):
    srv, port, songs = real
    _, job = _start(port, {"music": _upload(port, _song(songs / "tab.wav", 4.0)), "style": "hiphop"})
    viewer = _Viewer(port, job["live"]["stream"])
    viewer.wait_frames(3)
    viewer.response.close()  # the tab goes: its connection closes under the server
    viewer.conn.close()
    s = _wait(srv, job["id"], ("cancelled", "done", "error"), timeout=10)
    assert s["state"] == "cancelled" and s["live"]["frames"] < 4 * FPS - 10, s
    end = time.time() + 5
    while _live_threads() and time.time() < end:
        time.sleep(0.05)
    assert _live_threads() == []


# --- the rules, with a stand-in pipeline (nothing renders) ---------------------------------------


class _HeldPipeline:
    """A video job's dance waits until the test releases it: it holds the worker."""

    styles = ["hiphop", "jazz"]
    release = threading.Event()

    def __init__(self, *args):
        pass

    def generate(self, music, style, seed, timings):
        type(self).release.wait(30)
        raise InputError(None, "stand-in failure")


@pytest.fixture
def held(tmp_path):
    _HeldPipeline.release.clear()
    srv, port = _serve(tmp_path / "work", _HeldPipeline)
    yield srv, port, tmp_path
    _HeldPipeline.release.set()
    _stop(srv)


def test_only_the_page_itself_starts_a_live_session(held):
    srv, port, _ = held
    host = {"Host": f"127.0.0.1:{port}"}
    body = json.dumps({"music": "demo"}).encode()
    for headers in (
        dict(host, **{"Origin": "http://evil.example", "Content-Type": "application/json"}),
        dict(host, **{"Sec-Fetch-Site": "cross-site", "Content-Type": "application/json"}),
        dict(host, **{"Content-Type": "text/plain"}),
        {"Host": f"rebind.example:{port}", "Content-Type": "application/json"},
    ):
        status, answer = _request(port, "POST", "/api/live", body, headers)
        assert status == 403 and answer["error"].startswith("dance2video: error: "), (headers, answer)
    assert srv.app.jobs == {}
    status, job = _start(port, {"music": "demo"}, host)
    assert status == 200, job
    # Its stream and its stop answer only this machine's names, and the stop the page itself.
    assert _request(port, "GET", job["live"]["stream"], headers={"Host": f"rebind.example:{port}"})[0] == 403
    assert _request(port, "DELETE", f"/api/jobs/{job['id']}", headers={"Origin": "http://evil.example"})[0] == 403
    assert _request(port, "DELETE", f"/api/jobs/{job['id']}", headers=host)[0] == 200


def test_live_sessions_count_against_the_job_cap(held):
    srv, port, tmp = held
    _, video = _request(
        port, "POST", "/api/jobs", json.dumps({"music": "demo"}).encode(), {"Content-Type": "application/json"}
    )
    assert _wait(srv, video["id"], ("running",))["state"] == "running"  # it holds the worker
    lives = [_start(port, {"music": "demo"})[1]["id"] for _ in range(MAX_WAITING - 1)]
    assert [srv.app.status(j)["state"] for j in lives] == ["queued"] * (MAX_WAITING - 1)
    assert srv.app.status(lives[-1])["ahead"] == MAX_WAITING - 1
    status, answer = _start(port, {"music": "demo"})
    assert status == 429 and "jobs are waiting already" in answer["error"], answer
    status, _ = _request(
        port, "POST", "/api/jobs", json.dumps({"music": "demo"}).encode(), {"Content-Type": "application/json"}
    )
    assert status == 429
    # A queued live session is cancelled like a job; then there is room again.
    status, answer = _request(port, "DELETE", f"/api/jobs/{lives[0]}")
    assert status == 200 and answer["state"] == "cancelled", answer
    assert _start(port, {"music": "demo"})[0] == 200


def test_a_bad_song_is_refused_at_the_start_in_one_line(held):
    srv, port, tmp = held
    bad = tmp / "bad.mp3"
    bad.write_bytes(b"this is not audio\n" * 200)
    status, answer = _start(port, {"music": _upload(port, bad)})
    assert status == 400 and answer["error"].startswith("dance2video: error: bad.mp3: "), answer
    assert "\n" not in answer["error"] and str(srv.app.workdir) not in answer["error"]
    status, answer = _start(port, {"music": "demo", "size": 2000})
    assert status == 400 and "live size" in answer["error"], answer
    assert srv.app.jobs == {}


# --- the page in a real browser ------------------------------------------------------------------


@pytest.mark.slow
def test_page_live_mode_in_a_real_browser(real, tmp_path):
    """The Live button with an uploaded song: the canvas shows the dancer, the song plays in
    step (the page's measured offset is small), Stop ends it; a screenshot for the eye."""
    import os

    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    srv, port, songs = real
    base = f"http://127.0.0.1:{port}"
    song = _song(songs / "browser.wav", 6.0)
    driver = _browser(tmp_path)
    try:
        wait = WebDriverWait(driver, 60, poll_frequency=0.1)
        driver.get(base + "/")
        wait.until(lambda d: len(d.find_elements(By.CSS_SELECTOR, "#style option")) >= 1)
        driver.find_element(By.ID, "music").send_keys(str(song))
        driver.find_element(By.ID, "live").click()
        wait.until(lambda d: "sound" in d.find_element(By.ID, "live_info").text or d.find_element(By.ID, "error").text)
        assert driver.find_element(By.ID, "error").text == ""
        time.sleep(2.5)  # the page steps the song back in line within a second or so of its start
        info = driver.find_element(By.ID, "live_info").text
        playing = driver.execute_script(
            "const a = document.getElementById('live_audio'); return [a.paused, a.currentTime]"
        )
        assert playing[0] is False and playing[1] > 0.5, playing
        offset_ms = float(info.split("dancer ")[1].split(" ms")[0].replace("\u2212", "-").replace("+", ""))
        assert abs(offset_ms) < 60, info
        shot = (
            tmp_path
            if not os.environ.get("DANCE2VIDEO_SCREENSHOT")
            else __import__("pathlib").Path(__file__).resolve().parents[1] / "docs" / "img"
        ) / "web_live.png"
        driver.execute_script("window.scrollTo(0, 0)")
        assert driver.save_screenshot(str(shot))
        print(f"screenshot: {shot}; {info}")
        driver.find_element(By.ID, "stop").click()
        wait.until(lambda d: d.find_element(By.ID, "status").text == "live: stopped")
        assert driver.execute_script("return document.getElementById('live_audio').paused") is True
        end = time.time() + 5
        while _live_threads() and time.time() < end:
            time.sleep(0.05)
        assert _live_threads() == []
    finally:
        driver.quit()
