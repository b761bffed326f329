"""Live: latency bounded, frames in step with the music, bad standard input refused in one
line, Ctrl-C leaves a playable mp4, and the live dance moves on the beat."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import soundfile as sf

from generator.contract.constants import FPS, SAMPLE_RATE
from conftest import interruptible

LIVE = [sys.executable, "-m", "renderer.app.cli", "live"]
ENV = dict(os.environ, OMP_NUM_THREADS="1")


def click_song(path, seconds: float, bpm: float = 120.0, sr: int = SAMPLE_RATE, change_at=None, bpm2=None):
    """Clicks on the beat over a soft tone; the tempo may change at ``change_at`` s."""
    t = np.arange(int(seconds * sr)) / sr
    y = 0.05 * np.sin(2 * np.pi * 220 * t)
    beat, times = 0.0, []
    while beat < seconds:
        times.append(beat)
        beat += 60.0 / (bpm2 if change_at is not None and beat >= change_at else bpm)
    for b in times:
        i = int(b * sr)
        n = min(len(y) - i, int(0.03 * sr))
        y[i : i + n] += 0.8 * np.exp(-np.arange(n) / (0.005 * sr)) * np.sin(2 * np.pi * 1000 * np.arange(n) / sr)
    if path is not None:
        sf.write(path, y.astype(np.float32), sr)
    return y.astype(np.float32), np.asarray(times)


def test_tempo_follows_a_change():
    from generator.live_music import LiveFeatures

    y, _ = click_song(None, 16, bpm=100, change_at=8.0, bpm2=140)
    lf = LiveFeatures()
    seen = {}
    for i in range(0, len(y), 4410):
        lf.push(y[i : i + 4410])
        lf.update()
        seen[round((i + 4410) / SAMPLE_RATE, 1)] = lf.beats.bpm
    assert abs(seen[7.0] - 100) < 5
    assert abs(seen[16.0] - 140) < 6  # recovered within 8 s of the change


def test_file_live_mp4_latency_and_timing(tmp_path):
    from renderer.video import read_video, video_info

    song, out, stats = tmp_path / "clicks.wav", tmp_path / "live.mp4", tmp_path / "stats.json"
    click_song(song, 4.0)
    r = subprocess.run(
        LIVE + [str(song), "-o", str(out), "--stats-out", str(stats), "-q"],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    s = json.loads(stats.read_text())
    assert s["latency_median_s"] < 0.8 and s["latency_p95_s"] < 1.5
    # one frame per 1/fps of music: the video is as long as the music
    assert abs(s["frames"] - 4.0 * FPS) <= 3
    info = video_info(out)
    assert info["has_audio"] and info["size"] == (256, 256)
    assert sum(1 for _ in read_video(out)) == s["frames"]


def test_stdin_garbage_is_one_line_exit_2(tmp_path):
    out = tmp_path / "x.mp4"
    r = subprocess.run(LIVE + ["-", "-o", str(out)], input=os.urandom(20000), capture_output=True, env=ENV, timeout=60)
    assert r.returncode == 2
    lines = r.stderr.decode().strip().splitlines()
    assert len(lines) == 1 and "<stdin>" in lines[0], lines
    assert not out.exists()


def test_y4m_on_stdout_from_raw_pcm(tmp_path):
    y, _ = click_song(None, 2.0, sr=16000)
    pcm = (np.clip(y, -1, 1) * 32767).astype("<i2").tobytes()
    r = subprocess.run(
        LIVE + ["-", "--rate", "16000", "--channels", "1", "-o", "-", "-q", "--no-pace"],
        input=pcm,
        capture_output=True,
        env=ENV,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr.decode()
    head, _, body = r.stdout.partition(b"\n")
    assert head.startswith(b"YUV4MPEG2 W256 H256 F30:1")
    frame = len(b"FRAME\n") + 256 * 256 * 3 // 2
    assert len(body) % frame == 0 and abs(len(body) // frame - 2.0 * FPS) <= 3


def test_ctrl_c_leaves_a_playable_mp4(tmp_path):
    from renderer.video import read_video

    song, out = tmp_path / "clicks.wav", tmp_path / "live.mp4"
    click_song(song, 30.0)
    p = subprocess.Popen(
        LIVE + [str(song), "-o", str(out), "-q"], stderr=subprocess.PIPE, env=ENV, preexec_fn=interruptible
    )
    time.sleep(9.0)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=30)
    assert p.returncode == 130, err.decode()
    frames = sum(1 for _ in read_video(out))
    assert frames > 10


@pytest.fixture(scope="module")
def generator():
    from generator.sampling import DanceGenerator

    return DanceGenerator.from_pretrained()


def _live_dance(generator, style="hiphop"):
    """The live dance of the demo song, features and steps as live runs them, without waiting:
    (pixels (T, 21, 2), the song's offline features, the dancer)."""
    from generator.live_dance import LiveDancer
    from generator.live_music import LiveFeatures
    from generator.music import load_music, music_features
    from renderer.app.pipeline import demo_song
    from importlib import resources

    with resources.as_file(demo_song()) as path:
        music = load_music(path)
    y = music.samples / music.gain
    lf, dancer = LiveFeatures(), LiveDancer(generator, style, 0, lookahead=6, hop=6)
    out = []
    for i in range(0, len(y), 6 * 735):
        lf.push(y[i : i + 6 * 735])
        out.append(dancer.step(generator.stats.apply(lf.update())))
    live = dancer.to_pixels(np.concatenate(out))
    return live, music_features(music)[: len(live)], dancer


def test_live_dance_moves_on_the_beat(generator):
    """The live dance against the same dance shifted by half a beat, on the demo song."""
    from train.evaluation.motion_judge import dance_stats

    live, feats, _ = _live_dance(generator)
    s = dance_stats(live, feats)
    assert s["wrists"] > 0.1 and s["hip"] > 0.03  # it dances
    assert s["bas"] > s["ctl"]  # on the beat rather than between


def test_live_feet_stand_and_step_as_offline(generator):
    """The live dance keeps the offline foot step's machine between ticks: its standing feet
    barely slide (as offline), and its ankles move about as fast as the offline dance's;
    the same live dance with the feet left to the network skates."""
    from train.evaluation.motion_judge import dance_stats

    live, feats, dancer = _live_dance(generator, "rumba")
    assert dancer.stepper is not None  # the shipped file has a foot step
    offline = generator.generate(feats, style="rumba", seed=0).keypoints
    s_live, s_off = dance_stats(live, feats), dance_stats(offline, feats)
    assert s_live["skating"] <= max(0.4, 1.5 * s_off["skating"]), (s_live["skating"], s_off["skating"])
    assert 0.6 < s_live["ankles"] / s_off["ankles"] < 1.5, (s_live["ankles"], s_off["ankles"])
    generator.pin_feet = False
    try:
        loose, _, _ = _live_dance(generator, "rumba")
    finally:
        generator.pin_feet = True
    assert dance_stats(loose, feats)["skating"] > s_live["skating"] + 0.2


def test_live_dance_moves_as_much_as_offline_and_a_kept_offset_wanders(generator, monkeypatch):
    """Hips, wrists, ankles and spread of the live dance within 30 % of the offline dance of
    the same song; a live dance that kept every regeneration's offset (the fault the
    exponential fade mends) wanders off its clips and spreads far more."""
    import generator.live_dance as live_dance
    from train.evaluation.motion_judge import dance_stats

    live, feats, _ = _live_dance(generator, "hiphop")
    offline = dance_stats(generator.generate(feats, style="hiphop", seed=0).keypoints, feats)
    s = dance_stats(live, feats)
    ratios = {k: s[k] / offline[k] for k in ("hip", "wrists", "ankles", "spread")}
    assert all(0.7 <= r <= 1.3 for r in ratios.values()), ratios
    monkeypatch.setattr(live_dance, "_fade", lambda n: np.ones(n, np.float32))
    kept, _, _ = _live_dance(generator, "hiphop")
    assert dance_stats(kept, feats)["spread"] > 1.3 * offline["spread"]
