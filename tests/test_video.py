"""renderer.video: H.264 + AAC writing (atomic, song at its own loudness) and reading."""

from __future__ import annotations

import av
import numpy as np
import pytest

from generator.contract.errors import InputError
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
    assert len(audio) / 44100 == pytest.approx(1.5, abs=0.05)  # cut to the video's length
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


def _stereo_song(path, sr, seconds=2.0):
    import soundfile as sf

    t = np.arange(int(seconds * sr)) / sr
    y = np.stack([0.3 * np.sin(2 * np.pi * 440 * t), 0.2 * np.sin(2 * np.pi * 660 * t)], 1).astype(np.float32)
    sf.write(str(path), y, sr)


def _mux(tmp_path, music, name="s.mp4", frames=45):
    out = tmp_path / name
    with VideoWriter(out, 30, (32, 32), music=music) as w:
        for _ in range(frames):
            w.write(np.zeros((32, 32, 3), np.uint8))
    with av.open(str(out)) as c:
        a = c.streams.audio[0]
        audio = np.concatenate([f.to_ndarray() for f in c.decode(audio=0)], axis=1)
        return a.rate, a.channels, audio


def _peak_hz(x, sr):
    spec = np.abs(np.fft.rfft(x * np.hanning(len(x))))
    return np.argmax(spec) * sr / len(x)


@pytest.mark.parametrize("sr, out_rate", [(48000, 48000), (22050, 22050), (37800, 44100)])
def test_stereo_song_stays_stereo_at_its_rate(tmp_path, sr, out_rate):
    from generator.music import load_music

    _stereo_song(tmp_path / "song.wav", sr)
    music = load_music(tmp_path / "song.wav")
    assert (music.channels, music.source_rate) == (2, sr)
    rate, channels, audio = _mux(tmp_path, music)
    assert (rate, channels) == (out_rate, 2)  # 37.8 kHz is no AAC rate: 44.1 kHz
    mid = audio[:, rate // 4 : rate]
    # Each side keeps its own tone and loudness (the file's own, not the analysis loudness).
    assert _peak_hz(mid[0], rate) == pytest.approx(440, abs=3)
    assert _peak_hz(mid[1], rate) == pytest.approx(660, abs=3)
    assert np.sqrt(np.mean(mid**2, axis=1)) == pytest.approx([0.3 / np.sqrt(2), 0.2 / np.sqrt(2)], rel=0.05)
    assert audio.shape[1] / rate == pytest.approx(1.5, abs=0.05)


def test_changed_song_file_falls_back_to_the_analysed_mono(tmp_path):
    from generator.music import load_music

    _stereo_song(tmp_path / "song.wav", 48000)
    music = load_music(tmp_path / "song.wav")
    (tmp_path / "song.wav").unlink()  # e.g. an upload deleted before the mux
    rate, channels, audio = _mux(tmp_path, music)
    assert (rate, channels) == (44100, 1)
    assert _peak_hz(audio[0, rate // 4 : rate], rate) in (pytest.approx(440, abs=3), pytest.approx(660, abs=3))
    assert np.sqrt(np.mean(audio[0, rate // 4 : rate] ** 2)) > 0.05
