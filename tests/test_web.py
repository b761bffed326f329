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
    beat = (np.sin(2 * np.pi * 2 * t) > 0.6).astype(np.float32)  # 120 BPM pulses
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
    status, body = _post(f"{base}/api/upload?name=big.wav", b"\0" * 1_200_000)  # limit 1 MB
    assert (
        status == 413 and body["error"] == "dance2video: error: big.wav: upload is larger than the 1 MB limit (1.2 MB)"
    )
    assert list((srv.app.workdir / "uploads").iterdir()) == []
    status, body = _post(f"{base}/api/upload?name=../../evil.wav", b"x" * 10)
    assert status == 200
    ((path, _),) = srv.app.uploads.values()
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
        status, job = _post(
            f"{base}/api/jobs", json.dumps({"music": up["upload"], "style": "popping"}).encode(), "application/json"
        )
        assert status == 200, job
        ids.append(job["id"])
    assert _HeldPipeline.started.wait(30)
    first = _wait_state(base, ids[0], ("running",))
    second = _wait_state(base, ids[1], ("queued",))
    assert first["stage"] == "features" and second["ahead"] == 1  # the second waits its turn
    _HeldPipeline.release.set()
    for job_id, name in zip(ids, ("a.wav", "b.wav")):
        s = _wait_state(base, job_id, ("error", "done"))
        assert s["error"] == f"dance2video: error: {name}: stand-in failure"
    assert list((srv.app.workdir / "uploads").iterdir()) == []  # deleted when the job ended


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
    assert (
        srv.app._style_of({"style_mode": "mix", "mix": {"popping": 0.7, "locking": 0.3, "anime": 0}})
        == "hiphop:0.7,jazz:0.3"
    )  # the old names, resolved to the listed styles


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
    status, body = _post(
        f"{base}/api/jobs",
        json.dumps(
            {
                "music": up_song["upload"],
                "style_mode": "reference",
                "reference": up_ref["upload"],
                "preview": "skeleton",
                "size": 64,
                "seed": 1,
            }
        ).encode(),
        "application/json",
    )
    assert status == 200, body
    s = _wait_state(base, body["id"], ("error", "done"), timeout=240)
    assert s["state"] == "done" and s["progress"] == 1.0, s
    with av.open(str(srv.app.jobs[body["id"]].video)) as c:
        v, a = c.streams.video[0], c.streams.audio[0]
        assert (v.width, v.height, a.channels, a.rate) == (64, 64, 2, 44100)
        assert float(c.duration) / 1e6 == pytest.approx(1.5, abs=0.1)
    assert list((srv.app.workdir / "uploads").iterdir()) == []


class _SlowPipeline:
    """A stand-in pipeline whose video takes 20 s of frames (one per 10 ms, written as they
    come to a partial file), to be cancelled."""

    styles = ["popping", "locking"]
    frames_seen = 0

    def __init__(self, *args):
        pass

    def generate(self, music, style, seed, timings):
        from generator.contract.poses import PoseSequence

        timings.add("features", 0.0)
        kp = np.full((4, 21, 2), 128.0, np.float32) + np.arange(21, dtype=np.float32)[None, :, None]
        timings.add("generation", 0.0)
        return music, PoseSequence(kp, None)

    def result(self, music, poses, size, preview):
        return _SlowResult()


class _SlowResult:
    n_frames = 2000

    def save(self, path, progress):
        partial = Path(path).with_name(".partial.mp4")
        try:
            with open(partial, "wb") as f:
                for _ in range(self.n_frames):
                    time.sleep(0.01)
                    f.write(b"frame")
                    _SlowPipeline.frames_seen += 1
                    progress(1)
        finally:
            partial.unlink(missing_ok=True)
        Path(path).write_bytes(b"video")
        return path


def _delete(url, headers=None):
    status, _, body = _http(url, "DELETE", headers=headers)
    return status, json.loads(body)


@pytest.mark.parametrize("server", [_SlowPipeline], indirect=True)
def test_cancel_stops_a_running_job_and_a_queued_one(server, tmp_path):
    srv, base = server
    ids = []
    for name in ("a.wav", "b.wav"):
        _, up = _post(f"{base}/api/upload?name={name}", _song(tmp_path / name, 1.0, 8000).read_bytes())
        _, job = _post(f"{base}/api/jobs", json.dumps({"music": up["upload"]}).encode(), "application/json")
        ids.append(job["id"])
    running = ids[0]
    end = time.time() + 30
    while (s := srv.app.status(running))["done"] < 20 and time.time() < end:
        time.sleep(0.05)
    # The time left in the stage is measured from its speed: ~2000 frames of 10 ms.
    assert s["stage"] == "frames" and 5 < s["stage_left"] < 200 and s["left"] >= s["stage_left"] * 0.9, s
    # The queued one first: it never starts, and its upload goes at once.
    status, body = _post(f"{base}/api/jobs/{ids[1]}/cancel", b"")
    assert status == 200 and body["state"] == "cancelled", body
    status, body = _delete(f"{base}/api/jobs/{running}")
    assert status == 200 and body["state"] in ("running", "cancelled"), body
    s = _wait_state(base, running, ("cancelled", "done", "error"), timeout=10)
    assert s["state"] == "cancelled" and s["video"] is None, s
    seen = _SlowPipeline.frames_seen
    time.sleep(0.3)
    assert _SlowPipeline.frames_seen == seen < 1000  # the work stopped: the CPU is free
    assert srv.app.status(ids[1])["state"] == "cancelled" and srv.app.jobs[ids[1]].done == 0
    assert not (srv.app.workdir / "jobs" / running).exists()  # no partial file stays
    assert list((srv.app.workdir / "uploads").iterdir()) == []
    # An ended job stays as it ended; no such job is a 404; the worker goes on with new jobs.
    assert _delete(f"{base}/api/jobs/{running}")[1]["state"] == "cancelled"
    assert _delete(f"{base}/api/jobs/0123456789ab")[0] == 404
    _, job = _post(f"{base}/api/jobs", json.dumps({"music": "demo"}).encode(), "application/json")
    _wait_state(base, job["id"], ("running",))
    assert _delete(f"{base}/api/jobs/{job['id']}")[0] == 200
    assert _wait_state(base, job["id"], ("cancelled", "done", "error"))["state"] == "cancelled"


@pytest.mark.parametrize("server", [_SlowPipeline], indirect=True)
def test_requests_from_other_pages_and_foreign_hosts_are_refused(server):
    srv, base = server
    port = srv.server_address[1]
    _, job = _post(f"{base}/api/jobs", json.dumps({"music": "demo"}).encode(), "application/json")
    job_id = job["id"]
    evil = {"Origin": "http://evil.example", "Content-Type": "text/plain"}
    for method, path, data in (
        ("POST", "/api/jobs", b'{"music": "demo"}'),
        ("POST", "/api/upload?name=a.wav", b"x"),
        ("DELETE", f"/api/jobs/{job_id}", None),
        ("POST", f"/api/jobs/{job_id}/cancel", b""),
    ):
        status, _, body = _http(base + path, method, data, evil)
        assert status == 403 and "another page (http://evil.example)" in json.loads(body)["error"], (method, path)
    assert srv.app.status(job_id)["state"] in ("queued", "running") and len(srv.app.jobs) == 1
    # DNS rebinding: a page of evil.example whose name now points here sends its own Host.
    for method in ("GET", "HEAD", "POST", "DELETE"):
        status, _, _ = _http(f"{base}/api/jobs/{job_id}", method, None, {"Host": f"evil.example:{port}"})
        assert status == 403, method
    # The page itself (same origin, loopback names) is answered.
    for host in (f"127.0.0.1:{port}", f"localhost:{port}"):
        status, _, body = _http(f"{base}/api/jobs/{job_id}", "DELETE", None, {"Host": host, "Origin": f"http://{host}"})
        assert status == 200, body
    assert _wait_state(base, job_id, ("cancelled", "done", "error"))["state"] == "cancelled"


@pytest.mark.parametrize("server", [_HeldPipeline], indirect=True)
def test_head_is_answered_wherever_get_is(server, tmp_path):
    from renderer.app.web_jobs import Job

    srv, base = server
    video = tmp_path / "v.mp4"
    video.write_bytes(b"\0\0\0\x18ftypmp42" + b"x" * 1000)
    job = Job("0123456789ab", {}, [], state="done", stage="done", video=video)
    srv.app.jobs[job.id] = job
    srv.app.order.append(job.id)
    for path in (
        "/",
        "/index.html",
        "/api/options",
        f"/api/jobs/{job.id}",
        f"/api/jobs/{job.id}/video.mp4",
        f"/api/jobs/{job.id}/video.mp4?download=1",
        f"/api/jobs/{job.id}/skeleton.mp4",
        "/api/jobs/ffffffffffff",
        "/nowhere",
    ):
        g_status, g_headers, g_body = _http(base + path)
        h_status, h_headers, h_body = _http(base + path, "HEAD")
        assert (h_status, h_body) == (g_status, b""), path
        assert h_status != 501 and h_headers["Content-Type"] == g_headers["Content-Type"], path
        assert int(h_headers["Content-Length"]) == len(g_body), path
        assert h_headers.get("Content-Disposition") == g_headers.get("Content-Disposition"), path
    status, headers, body = _http(f"{base}/api/jobs/{job.id}/video.mp4", "HEAD", headers={"Range": "bytes=0-9"})
    assert (status, headers["Content-Range"], headers["Content-Length"], body) == (206, "bytes 0-9/1012", "10", b"")


def _cli_error_line(tmp_path, name: str, data: bytes) -> str:
    """What `dance2video features` prints for the same file."""
    folder = tmp_path / "cli"
    folder.mkdir()
    (folder / name).write_bytes(data)
    out = subprocess.run(
        [sys.executable, "-m", "renderer.app.cli", "features", name, "-o", "f.npz"],
        cwd=folder,
        capture_output=True,
        text=True,
        timeout=120,
    )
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
            pytest.fail(reason)  # CI has them all: a skip there would hide a broken install
        pytest.skip(reason)
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in (
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--autoplay-policy=no-user-gesture-required",
        "--window-size=1280,900",
        f"--user-data-dir={tmp_path / 'chromium-profile'}",
    ):
        opts.add_argument(flag)
    opts.set_capability("goog:loggingPrefs", {"performance": "ALL"})
    return webdriver.Chrome(options=opts, service=Service(CHROMEDRIVER))


def _viewport(driver, base, width, height, reload=True):
    """Show the page as a phone (width < 760: mobile, touch) or a desktop window does; reload
    it unless told not to (then it is laid out again as it is)."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    mobile = width < 760
    driver.execute_cdp_cmd(
        "Emulation.setDeviceMetricsOverride",
        {"width": width, "height": height, "deviceScaleFactor": 2 if mobile else 1, "mobile": mobile},
    )
    driver.execute_cdp_cmd("Emulation.setTouchEmulationEnabled", {"enabled": mobile})
    if not reload:
        return
    driver.get(base + "/")
    WebDriverWait(driver, 60, poll_frequency=0.1).until(
        lambda d: len(d.find_elements(By.CSS_SELECTOR, "#style option")) >= 1
    )


def _fits(driver, width, ids=("music", "style", "dancer", "seed", "size", "preview", "go")):
    """Nothing is wider than the screen and each control is shown whole inside its width
    (big enough for a thumb on a phone)."""
    vw, scroll, bad = driver.execute_script(
        """
        const vw = window.innerWidth, bad = [];
        for (const id of arguments[0]) {
          const e = document.getElementById(id), b = e.getBoundingClientRect();
          if (!(b.width > 0 && b.height > 0) || b.left < 0 || b.right > vw + 0.5
              || getComputedStyle(e).visibility === "hidden") bad.push(id + " " + JSON.stringify(b));
        }
        return [vw, document.documentElement.scrollWidth, bad];""",
        list(ids),
    )
    assert vw == width, (vw, width)
    assert scroll <= vw, f"the page is {scroll} px wide in a {vw} px window"
    assert bad == [], bad
    if width < 760:
        heights = driver.execute_script(
            "return arguments[0].map((id) => document.getElementById(id).getBoundingClientRect().height)",
            [i for i in ids if i in ("go", "stop")],
        )
        assert min(heights) >= 44, heights


def _requested_urls(driver) -> set[str]:
    urls = set()
    for entry in driver.get_log("performance"):
        msg = json.loads(entry["message"])["message"]
        if msg.get("method") == "Network.requestWillBeSent":
            urls.add(msg["params"]["request"]["url"])
    return urls


@pytest.mark.slow
def test_page_makes_a_video_in_a_real_browser(server, tmp_path):
    """On a phone (390 x 844): upload, style, start, progress with time left, the preview and
    the video with their sound, download. On a desktop (1280 x 800): the same page, a stop,
    and a bad file's one-line error. Both: nothing wider than the screen."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    srv, base = server
    srv.app.max_upload = 50_000_000
    styles = srv.app.styles()
    song = _song(tmp_path / "song4.wav")
    driver = _browser(tmp_path)
    try:
        wait = WebDriverWait(driver, 240, poll_frequency=0.1)
        _viewport(driver, base, 390, 844)
        _fits(driver, 390)
        assert len(driver.find_elements(By.CSS_SELECTOR, "#style option")) == len(styles)
        # The mix starts at an even blend; the videos play with their sound.
        driver.find_element(By.CSS_SELECTOR, "input[name=style_mode][value=mix]").click()
        weights = [float(e.get_attribute("value")) for e in driver.find_elements(By.CSS_SELECTOR, "#style_mix input")]
        assert len(weights) == len(styles) and len(set(weights)) == 1 and weights[0] > 0, weights
        _fits(driver, 390, ids=("music", "style_mix", "go"))
        driver.find_element(By.CSS_SELECTOR, "input[name=style_mode][value=name]").click()
        for vid in ("skeleton", "result"):
            assert driver.execute_script(
                f"const v = document.getElementById('{vid}'); return [v.muted, v.controls]"
            ) == [False, True], vid
        driver.find_element(By.ID, "music").send_keys(str(song))
        driver.find_element(By.CSS_SELECTOR, f"#style option[value={styles[-1]}]").click()
        driver.find_element(By.ID, "go").click()
        wait.until(lambda d: d.find_element(By.ID, "stop").is_displayed())
        _fits(driver, 390, ids=("bar", "stop", "status"))
        # The skeleton preview comes first, while the frames are still being rendered.
        wait.until(lambda d: d.find_element(By.ID, "skeleton").get_attribute("src"))
        assert not driver.find_element(By.ID, "result").get_attribute("src")
        wait.until(
            lambda d: (
                d.execute_script("return document.getElementById('result').readyState") >= 1
                or d.find_element(By.ID, "error").text
            )
        )
        assert driver.find_element(By.ID, "error").text == ""
        duration = driver.execute_script("return document.getElementById('result').duration")
        assert duration == pytest.approx(4.0, abs=0.1)
        played = driver.execute_async_script("""
            const done = arguments[arguments.length - 1], v = document.getElementById('result');
            v.play().then(() => setTimeout(() => done([v.currentTime, v.paused, v.videoWidth, v.muted, null]), 1200),
                          (e) => done([0, true, 0, v.muted, String(e)]));""")
        assert played[4] is None and played[0] > 0.5 and not played[1] and played[2] == 256, played
        assert played[3] is False  # it plays with the music
        assert driver.find_element(By.ID, "status").text == "done"
        assert float(driver.find_element(By.ID, "bar").get_attribute("value")) == 1.0
        assert not driver.find_element(By.ID, "stop").is_displayed()
        _fits(driver, 390, ids=("result", "download", "go"))
        href = driver.find_element(By.ID, "download").get_attribute("href")
        status, headers, body = _http(href)
        assert status == 200 and headers["Content-Disposition"] == 'attachment; filename="dance2video_song4.mp4"'
        assert body[4:8] == b"ftyp"
        assert list((srv.app.workdir / "uploads").iterdir()) == []
        # The page as a person sees it, on the phone and then in a desktop window: docs/img/web*.png
        # when asked for (DANCE2VIDEO_SCREENSHOT=1), so that a test run does not rewrite a tracked
        # file; PNGs in any case.
        shots = ROOT / "docs" / "img" if os.environ.get("DANCE2VIDEO_SCREENSHOT") else tmp_path
        driver.execute_script("window.scrollTo(0, document.getElementById('job').offsetTop)")
        assert driver.save_screenshot(str(shots / "web_phone.png"))
        _viewport(driver, base, 1280, 800, reload=False)
        _fits(driver, 1280, ids=("music", "style", "go", "bar", "result", "download"))
        driver.execute_script("window.scrollTo(0, 0)")
        assert driver.save_screenshot(str(shots / "web.png"))
        assert all((shots / n).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for n in ("web.png", "web_phone.png"))

        # A desktop window, the page loaded afresh: a long song, stopped once the time left shows.
        _viewport(driver, base, 1280, 800)
        _fits(driver, 1280)
        long_song = _song(tmp_path / "long.wav", 40.0, 22050)
        driver.find_element(By.ID, "music").send_keys(str(long_song))
        driver.find_element(By.ID, "go").click()
        wait.until(lambda d: " left in this stage" in d.find_element(By.ID, "left").text)
        assert driver.find_element(By.ID, "status").text.startswith("frames ")
        _fits(driver, 1280, ids=("bar", "left", "stop"))
        (job_id,) = [j for j, job in srv.app.jobs.items() if job.state == "running"]
        driver.find_element(By.ID, "stop").click()
        wait.until(lambda d: d.find_element(By.ID, "status").text == "stopped")
        assert srv.app.jobs[job_id].state == "cancelled" and srv.app.jobs[job_id].done < 1200
        assert not (srv.app.workdir / "jobs" / job_id).exists()
        # The rendering threads ended with the job: the CPU is free.
        end = time.time() + 10
        while any(t.name.startswith("render-") for t in threading.enumerate()) and time.time() < end:
            time.sleep(0.05)
        assert not any(t.name.startswith("render-") for t in threading.enumerate())
        assert driver.find_element(By.ID, "error").text == "" and not driver.find_element(By.ID, "stop").is_displayed()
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
        outside = {
            u
            for u in _requested_urls(driver)
            if u.split(":")[0] in ("http", "https", "ws", "wss") and not u.startswith(base + "/")
        }
        assert outside == set()
    finally:
        driver.quit()


def test_serve_command_prints_its_address_and_refuses_a_busy_port():
    import socket
    import tempfile

    before = set(Path(tempfile.gettempdir()).glob("dance2video-web-*"))
    proc = subprocess.Popen(
        [sys.executable, "-m", "renderer.app.cli", "serve", "--port", "0"], stderr=subprocess.PIPE, text=True
    )
    try:
        line = proc.stderr.readline()
        assert line.startswith("dance2video: serving on http://127.0.0.1:"), line
        base = line.split()[3].rstrip("/")
        page = _http(base + "/")[2].decode()
        assert "<title>dance2video</title>" in page and "http" not in page.split("<script>")[1]
    finally:
        proc.terminate()
        proc.wait(30)
    assert proc.returncode == 128 + 15  # SIGTERM: stopped, not failed
    assert set(Path(tempfile.gettempdir()).glob("dance2video-web-*")) == before  # its files went with it
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        out = subprocess.run(
            [sys.executable, "-m", "renderer.app.cli", "serve", "--port", str(port)],
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert out.returncode == 2
    assert out.stderr.strip() == f"dance2video: error: 127.0.0.1:{port}: cannot listen there (Address already in use)"
    assert set(Path(tempfile.gettempdir()).glob("dance2video-web-*")) == before
