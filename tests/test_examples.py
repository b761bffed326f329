"""Every script in examples/ runs on small inputs."""
from __future__ import annotations

import runpy
import sys

import av
import numpy as np
import pytest
import soundfile as sf

from generator.constants import SAMPLE_RATE

from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.fixture(scope="module")
def song(tmp_path_factory):
    t = np.arange(int(2.5 * SAMPLE_RATE)) / SAMPLE_RATE
    y = 0.3 * np.sin(2 * np.pi * 220 * t) * (np.sin(2 * np.pi * 2 * t) > 0)
    path = tmp_path_factory.mktemp("ex") / "song.wav"
    sf.write(path, y.astype(np.float32), SAMPLE_RATE)
    return path


def run_example(name, *args):
    argv = sys.argv
    sys.argv = [name, *map(str, args)]
    try:
        runpy.run_path(str(EXAMPLES / name), run_name="__main__")
    finally:
        sys.argv = argv


def n_frames(path):
    with av.open(str(path)) as c:
        return sum(1 for _ in c.decode(video=0))


def test_music_to_video(song, tmp_path):
    out = tmp_path / "a.mp4"
    run_example("music_to_video.py", song, "-o", out, "--style", "anime")
    assert n_frames(out) == 75


def test_three_styles(song, tmp_path):
    out = tmp_path / "b.mp4"
    run_example("three_styles.py", song, "-o", out)
    with av.open(str(out)) as c:
        assert c.streams.video[0].codec_context.width == 3 * c.streams.video[0].codec_context.height


def test_style_from_reference(song, tmp_path):
    from train.synthetic.choreography import choreograph
    from generator import load_music, music_features
    ref = choreograph(music_features(load_music(song)), "locking", seed=0)
    ref.save(tmp_path / "ref.npz")
    out = tmp_path / "c.mp4"
    run_example("style_from_reference.py", tmp_path / "ref.npz", song, "-o", out)
    assert n_frames(out) == 75
