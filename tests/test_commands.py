"""The success path of every `dance2video` command on the shipped models: what a user runs.

make (plain, --poses-out, --preview skeleton and side-by-side, --style REF.mp4), demo (the
installed console script, in a fresh process), generate --preview-video, render --music,
features and styles. Each output is opened and checked: the streams, every frame, the dancer
in the picture, the poses against the video. A 2 s song keeps the whole file near a minute.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import av
import numpy as np
import pytest
from conftest import write_drum_song

from generator.contract.constants import SAMPLE_RATE
from generator.contract.poses import PoseSequence
from renderer.app.cli import main

SECONDS = 2.0
FRAMES = int(SECONDS * 30)
AAC_TAIL_S = 0.05  # decoded AAC ends on whole 1024-sample frames: up to ~2 of them past the end


def need(ok: bool, reason: str) -> None:
    """Skip for a missing extra, but fail in CI (CI installs them all), saying why."""
    if not ok:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"CI=true but {reason}")
        pytest.skip(reason)


@pytest.fixture(scope="module")
def song(tmp_path_factory):
    """Two seconds of kick drum and bass at 120 BPM."""
    return write_drum_song(tmp_path_factory.mktemp("song") / "song.wav", SECONDS, SAMPLE_RATE)


def run(capsys, *args) -> str:
    """``dance2video ARGS`` in this process; its stdout. Exit status 0 or the test fails."""
    rc = main([str(a) for a in args])
    out, err = capsys.readouterr()
    assert rc == 0, f"dance2video {' '.join(map(str, args))} -> {rc}: {err}"
    return out


def video(path: Path) -> tuple[np.ndarray, float, float]:
    """All frames (T, H, W, 3), the fps, and the sound's length in seconds (0 without sound)."""
    assert path.is_file(), f"{path} was not written"
    with av.open(str(path)) as c:
        assert c.streams.video[0].codec_context.name == "h264"
        fps = float(c.streams.video[0].average_rate)
        frames = np.stack([f.to_ndarray(format="rgb24") for f in c.decode(video=0)])
    sound = 0.0
    with av.open(str(path)) as c:
        if c.streams.audio:
            assert c.streams.audio[0].codec_context.name == "aac"
            sound = sum(f.samples for f in c.decode(audio=0)) / c.streams.audio[0].rate
    assert not [p for p in path.parent.iterdir() if p.name.startswith(".")], "a temporary was left behind"
    return frames, fps, sound


def figure(frame: np.ndarray) -> np.ndarray:
    """Pixels of the dancer: far from their row's median colour (the room changes only by row)."""
    f = frame.astype(np.float32)
    return np.abs(f - np.median(f, axis=1, keepdims=True)).sum(-1) > 60


def assert_dancer_on_poses(frames: np.ndarray, poses: PoseSequence) -> None:
    """Every 10th frame shows a figure of dancer size where the poses put her."""
    size = frames.shape[1]
    for t in range(0, len(frames), 10):
        ys, xs = np.nonzero(figure(frames[t]))
        assert len(xs) > 0.01 * size * size, f"frame {t}: no dancer in the picture"
        kp = np.clip(poses.keypoints[t][poses.confidence[t] > 0] * size / poses.size[0], 0, size)
        dx, dy = np.median(xs) - np.median(kp[:, 0]), np.median(ys) - np.median(kp[:, 1])
        assert abs(dx) < 0.12 * size and abs(dy) < 0.2 * size, f"frame {t}: the dancer is off her poses by {dx, dy}"


@pytest.fixture(scope="module")
def made(song, tmp_path_factory):
    """`make` plain (with --poses-out) and with each preview, same song, style and seed."""
    folder = tmp_path_factory.mktemp("make")
    outs = {}
    for preview in ("none", "skeleton", "side-by-side"):
        out = folder / f"{preview}.mp4"
        args = ["make", song, "-o", out, "--style", "locking", "--seed", "2", "--preview", preview]
        if preview == "none":
            args += ["--poses-out", folder / "poses.npz"]
        assert main([str(a) for a in args]) == 0
        outs[preview] = video(out)
    from renderer.render import Renderer

    poses = PoseSequence.load(folder / "poses.npz")
    return outs, poses, Renderer.from_pretrained().normalize_poses(poses)


def test_make_writes_the_dancer_dancing_the_song(made):
    outs, poses, dancer = made
    frames, fps, sound = outs["none"]
    assert fps == 30 and len(frames) == FRAMES == len(poses)  # one frame per pose, the song's length
    assert 0 <= sound - SECONDS < AAC_TAIL_S
    assert frames.shape[1:] == (256, 256, 3)
    assert_dancer_on_poses(frames, dancer)
    motion = np.abs(np.diff(frames.astype(np.float32), axis=0)).mean(axis=(1, 2, 3))
    assert motion.mean() > 0.05, "the picture stands still"  # a repeated frame scores ~0.01


def test_make_previews(made):
    outs, _, dancer = made
    plain, skeleton, side = outs["none"][0], outs["skeleton"][0], outs["side-by-side"][0]
    assert skeleton.shape == plain.shape and side.shape == (FRAMES, 256, 512, 3)
    drawn = np.abs(skeleton.astype(int) - plain).sum(-1) > 120  # the stick figure over the dancer
    assert 0.003 < drawn.mean() < 0.2
    ys, xs = np.nonzero(drawn[30])
    kp = dancer.keypoints[30] * 256 / dancer.size[0]
    assert abs(xs.mean() - kp[:, 0].mean()) < 20 and abs(ys.mean() - kp[:, 1].mean()) < 30
    err = ((side[:, :, 256:].astype(np.float64) - plain) ** 2).mean()
    assert 10 * np.log10(255**2 / err) > 30  # the dancer on the right
    stick = side[:, :, :256].max(-1) > 40  # the stick figure on black on the left
    assert 0.003 < stick.mean() < 0.2
    np.testing.assert_array_less(np.abs(np.nonzero(stick[30])[1].mean() - kp[:, 0].mean()), 20)


def test_make_takes_the_style_from_a_reference_video(song, tmp_path, capsys):
    from renderer.detect.backends import mediapipe_available

    need(mediapipe_available(), "MediaPipe (the 'pose' extra) is not installed")
    from generator.music import load_music, music_features
    from renderer.video import VideoWriter
    from train.data.synthetic.choreography import choreograph
    from train.data.synthetic.dancer import draw_dancer

    ref = tmp_path / "ref.mp4"
    dance = choreograph(music_features(load_music(song)), "anime", seed=1, size=(192, 192))
    with VideoWriter(ref, 30, (192, 192)) as w:
        for kp, cf in zip(dance.keypoints, dance.confidence):
            w.write(draw_dancer(kp, cf, "chloe", (192, 192)))
    out = tmp_path / "ref_style.mp4"
    run(capsys, "make", song, "-o", out, "--style", ref, "--poses-out", tmp_path / "p.npz")
    frames, _, _ = video(out)
    assert len(frames) == FRAMES == len(PoseSequence.load(tmp_path / "p.npz"))


def test_progress_off_a_terminal_is_a_line_every_interval():
    """Off a terminal: nothing within the first interval, then a line (stage, percent, time
    left) each time an interval of work has passed; on a terminal a bar; --quiet: nothing."""
    import io

    from renderer.app.progress import Progress

    now = [100.0]
    log = io.StringIO()
    p = Progress(stream=log, tty=False, interval=5.0, clock=lambda: now[0], ticker=False)
    p.stage("loading the models")
    now[0] += 3.0
    p.update(0)
    assert log.getvalue() == ""  # a short command prints no progress
    p.stage("rendering", total=160)
    for _ in range(160):  # 16 frames a second: 10 s of frames
        now[0] += 0.0625
        p.update(1)
    p.stage("encoding the sound track")
    now[0] += 6.0
    p.update(0)
    p.close()
    lines = log.getvalue().splitlines()
    # 5 s of work after the start (3 s loading, 2 s rendering), then 5 s later, then 6 s later.
    assert lines == [
        "dance2video: rendering 20 % (32/160 frames), 8 s left",
        "dance2video: rendering 70 % (112/160 frames), 3 s left",
        "dance2video: encoding the sound track, 6 s so far",
    ], lines
    quiet = io.StringIO()
    with Progress(stream=quiet, tty=False, quiet=True, interval=0.0) as q:
        q.stage("rendering", total=3)
        q.update(3)
    assert quiet.getvalue() == ""
    bar = io.StringIO()
    with Progress(stream=bar, tty=True) as b:  # a terminal: the tqdm bar, as before
        b.stage("rendering", total=3)
        b.update(3)
    assert bar.getvalue().startswith("\rrendering:   0%|") and "dance2video:" not in bar.getvalue()


def test_make_into_a_log_shows_progress_and_quiet_silences_it(song, tmp_path, capfd, monkeypatch):
    """`dance2video make SONG -o OUT 2> log`: stderr is not a terminal, so progress comes as
    lines (here every 0.2 s instead of 4 s), even through stages that report nothing."""
    import re
    import time

    import renderer.app.progress as progress

    monkeypatch.setattr(progress, "INTERVAL", 0.2)
    started = time.monotonic()
    assert main(["make", str(song), "-o", str(tmp_path / "out.mp4"), "--style", "locking"]) == 0
    wall = time.monotonic() - started
    out, err = capfd.readouterr()
    lines = err.splitlines()
    assert all(line.startswith("dance2video: ") for line in lines), lines
    assert len(lines) >= wall / 0.2 / 3, (wall, lines)  # the ticker prints while any stage runs
    frames = [
        line
        for line in lines
        if re.fullmatch(r"dance2video: rendering \d+ % \(\d+/60 frames\), (\d+ s left|time left not known yet)", line)
    ]
    assert any(line.endswith(" s left") for line in frames), lines
    # (the models load before the first tick when an earlier test of the run has loaded them)
    assert "out.mp4: 2.0 s of music, 60 frames" in out and "dance2video:" not in out
    assert main(["make", str(song), "-o", str(tmp_path / "quiet.mp4"), "--quiet"]) == 0
    out, err = capfd.readouterr()
    assert err == "" and "quiet.mp4: 2.0 s of music" in out


def test_demo_runs_from_the_installed_command(tmp_path):
    exe = Path(sys.executable).with_name("dance2video")
    cmd = [str(exe)] if exe.is_file() else [sys.executable, "-m", "renderer.app.cli"]
    r = subprocess.run(cmd + ["demo", "-o", str(tmp_path / "demo.mp4")], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "real-time factor" in r.stdout
    frames, fps, sound = video(tmp_path / "demo.mp4")
    assert frames.shape[2] == 2 * frames.shape[1] == 512  # side by side by default
    assert len(frames) > 10 * fps and 0 <= sound - len(frames) / fps < AAC_TAIL_S
    assert figure(frames[len(frames) // 2, :, 256:]).mean() > 0.01


def test_generate_render_features_styles(song, tmp_path, capsys):
    poses_path, skel = tmp_path / "g.npz", tmp_path / "skel.mp4"
    run(
        capsys,
        "generate",
        song,
        "-o",
        poses_path,
        "--style",
        "popping:0.5,anime:0.5",
        "--seed",
        "3",
        "--preview-video",
        skel,
    )
    poses = PoseSequence.load(poses_path)
    assert len(poses) == FRAMES and poses.size == (256, 256) and np.isfinite(poses.keypoints).all()
    frames, _, sound = video(skel)
    assert len(frames) == FRAMES and sound > 0
    lit = frames.max(-1) > 40  # limbs drawn where the joints are
    kp = poses.keypoints[FRAMES // 2]
    assert lit[FRAMES // 2].mean() > 0.003
    assert abs(np.nonzero(lit[FRAMES // 2])[1].mean() - kp[:, 0].mean()) < 20

    out = tmp_path / "r.mp4"
    run(capsys, "render", poses_path, "-o", out, "--music", song, "--size", "128")
    frames, fps, sound = video(out)
    assert frames.shape == (FRAMES, 128, 128, 3) and 0 <= sound - SECONDS < AAC_TAIL_S
    from renderer.render import Renderer

    assert_dancer_on_poses(frames, Renderer.from_pretrained().normalize_poses(poses))

    feats = tmp_path / "f.npz"
    text = run(capsys, "features", song, "-o", feats)
    with np.load(feats, allow_pickle=False) as f:
        assert f["features"].shape == (FRAMES, 36) and np.isfinite(f["features"]).all()
        assert f["features"][:, 35].sum() >= 2  # the drum's beats are flagged
    assert "BPM" in text

    names = run(capsys, "styles").split()
    assert sorted(names) == ["cha-cha", "hiphop", "jazz", "modern", "rumba", "waltz"]
