"""Every script in examples/ runs on small inputs (and a new script without a test fails here)."""

from __future__ import annotations

import runpy
import sys

import av
import numpy as np
import pytest
import soundfile as sf

from generator.contract.constants import SAMPLE_RATE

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
    except SystemExit as done:  # a script that ends with ``raise SystemExit(main())``
        assert done.code in (0, None), f"{name} exited with {done.code}"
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
    from train.data.synthetic.choreography import choreograph
    from generator import load_music, music_features

    ref = choreograph(music_features(load_music(song)), "locking", seed=0)
    ref.save(tmp_path / "ref.npz")
    out = tmp_path / "c.mp4"
    run_example("style_from_reference.py", tmp_path / "ref.npz", song, "-o", out)
    assert n_frames(out) == 75


def test_fine_tune_new_dancer(tmp_path, capsys):
    # The shipped dancer to start from draws a 256 px room: the size must be its size.
    run_example("fine_tune_new_dancer.py", "--out", tmp_path, "--size", "256", "--steps", "2", "--frames", "16")
    text = capsys.readouterr().out
    weights = tmp_path / "run" / "renderer.safetensors"
    assert f"weights: {weights}" in text and "fine-tune from" in text
    from renderer.render import Renderer
    from generator.contract.poses import PoseSequence

    r = Renderer.from_pretrained(weights, device="cpu", precision="fp32")
    assert r.size == 256
    poses = PoseSequence.load(tmp_path / "dancer" / "poses.npz")
    frames = list(r.render(r.normalize_poses(poses.slice(0, 3))))
    assert len(frames) == 3 and frames[0].shape == (256, 256, 3) and frames[0].std() > 5


def test_synthetic_world(tmp_path, capsys):
    import cv2
    from train.data.synthetic.moves import STYLES

    run_example("synthetic_world.py", "--out", tmp_path, "--seconds", "2")
    sheet = cv2.imread(str(tmp_path / "contact_sheet.png"))
    assert sheet is not None and sheet.shape[1] == 3 * len(STYLES) * 256 and sheet.std() > 10
    for style in STYLES:
        assert n_frames(tmp_path / f"skeleton_{style}.mp4") == 60
    assert len(list(tmp_path.glob("dancer_*.mp4"))) == 1


def test_every_example_has_a_test():
    tested = {
        "music_to_video.py",
        "three_styles.py",
        "style_from_reference.py",
        "fine_tune_new_dancer.py",
        "synthetic_world.py",
    }
    assert {p.name for p in EXAMPLES.glob("*.py")} == tested
