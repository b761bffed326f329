"""renderer.video: H.264 + AAC writing (atomic, song at its own loudness) and reading."""
from __future__ import annotations

import av
import numpy as np
import pytest

from generator.errors import InputError
from generator.music import music_from_array
from renderer.video import VideoWriter, read_video, video_info


def test_write_read_round_trip_with_music(tmp_path):
    sr = 22050
    y = (0.3 * np.sin(2 * np.pi * 440 * np.arange(int(2.5 * sr)) / sr)).astype(np.float32)
    path = tmp_path / "a.mp4"
    frames = [np.full((48, 64, 3), v, np.uint8) for v in np.linspace(0, 250, 45).astype(np.uint8)]
    with VideoWriter(path, 30, (64, 48), music=music_from_array(y, sr)) as w:
        for f in frames:
            w.write(f)
    info = video_info(path)
    assert info == {"fps": 30.0, "frames": 45, "size": (64, 48), "has_audio": True}
    back = list(read_video(path))
    assert len(back) == 45 and back[0].shape == (48, 64, 3)
    assert np.abs(back[30].astype(int) - frames[30].astype(int)).mean() < 4
    with av.open(str(path)) as c:
        audio = np.concatenate([f.to_ndarray().reshape(-1) for f in c.decode(audio=0)])
    assert len(audio) / 44100 == pytest.approx(1.5, abs=0.05)       # cut to the video's length
    assert np.sqrt(np.mean(audio[4000:-4000] ** 2)) == pytest.approx(0.3 / np.sqrt(2), rel=0.05)
    assert [p.name for p in tmp_path.iterdir()] == ["a.mp4"]


def test_failure_leaves_no_file(tmp_path):
    with pytest.raises(RuntimeError):
        with VideoWriter(tmp_path / "b.mp4", 30, (32, 32)) as w:
            w.write(np.zeros((32, 32, 3), np.uint8))
            raise RuntimeError("stop")
    assert list(tmp_path.iterdir()) == []


def test_unreadable_videos(tmp_path):
    (tmp_path / "x.mp4").write_text("not a video")
    with pytest.raises(InputError, match="x.mp4"):
        list(read_video(tmp_path / "x.mp4"))
    with pytest.raises(InputError, match="not found"):
        video_info(tmp_path / "absent.mp4")
