"""`dance2video features` on good and bad input: exit 2, one stderr line, no traceback,
no output file."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import soundfile as sf

from generator.contract.constants import SAMPLE_RATE
from generator.music import load_features
from renderer.app.cli import main

SR = SAMPLE_RATE


def song(seconds=2.0):
    t = np.arange(int(seconds * SR)) / SR
    y = 0.2 * np.sin(2 * np.pi * 330 * t) * (1 + np.sin(2 * np.pi * 2 * t))
    return y.astype(np.float32)


def make_input(tmp_path, kind):
    path = tmp_path / f"{kind}.wav"
    if kind == "missing":
        return path
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "text":
        path = tmp_path / "notes.mp3"
        path.write_text("not audio at all\n" * 100)
    elif kind == "silent":
        sf.write(str(path), np.zeros(2 * SR, np.float32), SR)
    elif kind == "short":
        sf.write(str(path), song(0.5), SR)
    elif kind == "nan":
        sf.write(str(path), np.full(2 * SR, np.nan, np.float32), SR, subtype="FLOAT")
    elif kind == "truncated":
        sf.write(str(path), song(2.0), SR)
        path.write_bytes(path.read_bytes()[:60])  # header claims more than is there
    elif kind == "folder":
        path = tmp_path / "a_folder"
        path.mkdir()
    return path


@pytest.mark.parametrize("kind", ["missing", "empty", "text", "silent", "short", "nan", "truncated", "folder"])
def test_bad_input_exits_2_with_one_line(tmp_path, capfd, kind):
    src = make_input(tmp_path, kind)
    out = tmp_path / "feats.npz"
    assert main(["features", str(src), "-o", str(out)]) == 2
    captured = capfd.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("dance2video: error: ") and str(src) in lines[0]
    assert "Traceback" not in captured.err and captured.out == ""
    assert not out.exists()
    assert {p.name for p in tmp_path.iterdir()} <= {src.name}  # no output, no temporary


def test_bad_input_keeps_an_existing_output(tmp_path, capfd):
    out = tmp_path / "feats.npz"
    out.write_bytes(b"old")
    assert main(["features", str(make_input(tmp_path, "silent")), "-o", str(out)]) == 2
    assert out.read_bytes() == b"old"


def test_missing_output_folder_is_one_line(tmp_path, capfd):
    src = tmp_path / "song.wav"
    sf.write(str(src), song(), SR)
    assert main(["features", str(src), "-o", str(tmp_path / "nowhere" / "f.npz")]) == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "does not exist" in err[0]


def test_good_input_writes_features(tmp_path, capfd):
    src = tmp_path / "song.flac"
    sf.write(str(src), song(3.0), SR)
    out = tmp_path / "f.npz"
    assert main(["features", str(src), "-o", str(out)]) == 0
    assert load_features(out).shape == (90, 36)
    assert "90 frames" in capfd.readouterr().out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.npz", "song.flac"]


def test_real_command_line(tmp_path):
    """The installed entry point, in a fresh process: bad input -> status 2, one line."""
    src = make_input(tmp_path, "text")
    out = tmp_path / "f.npz"
    proc = subprocess.run(
        [sys.executable, "-m", "renderer.app.cli", "features", str(src), "-o", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr
    assert str(src) in proc.stderr and not out.exists()


def test_output_onto_a_folder_is_refused_and_the_folder_kept(tmp_path, capfd):
    src = tmp_path / "song.wav"
    sf.write(str(src), song(), SR)
    folder = tmp_path / "My Music"
    folder.mkdir()
    (folder / "keep.txt").write_text("precious")
    assert main(["features", str(src), "-o", str(folder)]) == 2
    assert "is a folder" in capfd.readouterr().err
    assert (folder / "keep.txt").read_text() == "precious"
