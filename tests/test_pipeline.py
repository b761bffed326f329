"""End to end: music in, mp4 with the song out, on the shipped models."""

from __future__ import annotations

import subprocess
import sys

import av
import numpy as np
import pytest
from conftest import write_drum_song

from generator import PoseSequence
from generator.contract.constants import SAMPLE_RATE
from renderer import Pipeline
from renderer.labelmap import draw_skeleton

SECONDS = 3.0


@pytest.fixture(scope="module")
def song(tmp_path_factory):
    """A few seconds of drums and a bass line at 120 BPM."""
    return write_drum_song(tmp_path_factory.mktemp("song") / "song.wav", SECONDS, SAMPLE_RATE, swell=True)


@pytest.fixture(scope="module")
def pipe():
    return Pipeline.from_pretrained()


def streams(path):
    with av.open(str(path)) as c:
        v = [s for s in c.streams if s.type == "video"]
        a = [s for s in c.streams if s.type == "audio"]
        assert len(v) == 1 and len(a) == 1
        assert v[0].codec_context.name == "h264" and a[0].codec_context.name == "aac"
        fps = float(v[0].average_rate)
        n_video = sum(1 for _ in c.decode(video=0))
    with av.open(str(path)) as c:
        n_audio = sum(f.samples for f in c.decode(audio=0))
        rate = c.streams.audio[0].rate
    return n_video / fps, n_audio / rate, fps


def test_pipeline_writes_mp4_as_long_as_the_song(pipe, song, tmp_path):
    out = tmp_path / "out.mp4"
    result = pipe(song, style="locking", seed=3)
    result.save(out)
    video_s, audio_s, fps = streams(out)
    assert abs(video_s - SECONDS) <= 1 / fps
    assert abs(audio_s - video_s) <= 1 / fps
    assert len(list(tmp_path.iterdir())) == 1  # no temporary left behind


def test_api_and_cli_give_the_same_poses(pipe, song, tmp_path):
    out = tmp_path / "p.npz"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "renderer.app.cli",
            "generate",
            str(song),
            "-o",
            str(out),
            "--style",
            "anime",
            "--seed",
            "7",
        ],
        check=True,
        capture_output=True,
    )
    cli = PoseSequence.load(out)
    _, api = pipe.generate(song, style="anime", seed=7)
    np.testing.assert_allclose(cli.keypoints, api.keypoints, atol=1e-4)
    _, other = pipe.generate(song, style="anime", seed=8)
    assert np.abs(other.keypoints - api.keypoints).mean() > 1.0  # the seed matters


def test_side_by_side_preview_is_in_sync(pipe, song):
    result = pipe(song, style="popping", seed=1, preview="side-by-side")
    size = result.size
    for t, frame in enumerate(result.frames()):
        assert frame.shape == (size, 2 * size, 3)
        stick = draw_skeleton(result.dancer_poses.keypoints[t], result.dancer_poses.confidence[t], (size, size))
        np.testing.assert_array_equal(frame[:, :size], stick)
        if t % 20 == 0:  # the rendered dancer stands where the skeleton is
            dancer = frame[:, size:].astype(np.float32)
            # The room is much wider than the dancer and changes from top to bottom (wall, floor):
            # each row's median colour is its background.
            background = np.median(dancer, axis=1, keepdims=True)
            person = np.abs(dancer - background).sum(-1) > 60
            ys, xs = np.nonzero(person)
            kp = result.dancer_poses.keypoints[t][result.dancer_poses.confidence[t] > 0]
            assert len(xs) > 100
            assert abs(xs.mean() - kp[:, 0].mean()) < 0.1 * size
            assert abs(ys.mean() - kp[:, 1].mean()) < 0.15 * size
        if t >= 60:
            break


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "renderer.app.cli", *map(str, args)], capture_output=True, text=True)


@pytest.mark.parametrize("case", ["bad_audio", "unknown_style", "missing_weights", "foreign_weights", "unwritable"])
def test_bad_input_through_the_pipeline(case, song, tmp_path):
    out = tmp_path / "out.mp4"
    args = ["make", song, "-o", out]
    if case == "bad_audio":
        bad = tmp_path / "bad.mp3"
        bad.write_text("this is not audio\n")
        args[1] = bad
    elif case == "unknown_style":
        args += ["--style", "no-such-style"]
    elif case == "missing_weights":
        args += ["--dancer", tmp_path / "nope.safetensors"]
    elif case == "foreign_weights":
        from safetensors.numpy import save_file

        foreign = tmp_path / "foreign.safetensors"
        save_file({"w": np.zeros(3, np.float32)}, str(foreign))
        args += ["--generator", foreign]
    elif case == "unwritable":
        args[3] = out = tmp_path / "no" / "such" / "dir" / "out.mp4"
    r = run_cli(*args)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not out.exists()
    assert not [p for p in tmp_path.rglob("*.mp4")]
