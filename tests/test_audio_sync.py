"""Audio sync to the millisecond: marker frames muxed against marker clicks, timed in the
decoded mp4 (video frame times against the decoded sound's sample times).

The song is a click track: silence with a click exactly at the start of frames 15, 40 and
70. The frames come through ``DanceResult.save`` (the pipeline's own writing path) from a
renderer that draws white on those frames and black elsewhere. Stream lengths within a frame
(``test_pipeline.py``) let ~33 ms through; this sees a few milliseconds.
"""

from __future__ import annotations

import av
import numpy as np
import pytest
import soundfile as sf

from generator.music import load_music
from generator.contract.poses import PoseSequence
from generator.contract.skeleton import N_JOINTS
from renderer.app.pipeline import DanceResult, Timings

FPS = 30
RATE = 44100  # an AAC rate: the song's samples reach the encoder unresampled
MARKERS = (15, 40, 70)
FRAMES = 90
TOLERANCE_S = 0.005


class MarkerRenderer:
    """Stands in for the dancer: white frames at the markers, black elsewhere."""

    size = 64

    def render(self, poses):
        for t in range(len(poses)):
            yield np.full((self.size, self.size, 3), 255 if t in MARKERS else 0, np.uint8)


def click_track(path, rate=RATE, offset_s=0.0):
    y = np.zeros(int(FRAMES / FPS * rate), np.float32)
    for t in MARKERS:
        i = int(round((t / FPS + offset_s) * rate))
        y[i : i + 64] = 0.9 * np.sign(np.sin(2 * np.pi * 2000 * np.arange(64) / rate) + 1e-9)  # a 1.5 ms click
    sf.write(path, y, rate)
    return path


def marker_times(path):
    """(times of the bright frames, times of the clicks' onsets) in the decoded mp4, in seconds."""
    with av.open(str(path)) as c:
        frames = [(f.time, f.to_ndarray(format="gray").mean()) for f in c.decode(video=0)]
    with av.open(str(path)) as c:
        rate = c.streams.audio[0].rate
        chunks = [(f.time, f.to_ndarray()) for f in c.decode(audio=0)]  # planar: (channels, samples)
    video = [t for t, level in frames if level > 128]
    sound = np.abs(np.concatenate([a[0] for _, a in chunks]))
    loud = np.flatnonzero(sound > 0.45)
    onsets = loud[np.concatenate([[True], np.diff(loud) > rate // 10])]  # the first loud sample of each click
    return np.asarray(video), chunks[0][0] + onsets / rate


def save_markers(song, out):
    music = load_music(song)
    poses = PoseSequence(
        np.zeros((FRAMES, N_JOINTS, 2), np.float32), np.ones((FRAMES, N_JOINTS), np.float32), float(FPS), (64, 64)
    )
    DanceResult(music, poses, poses, MarkerRenderer(), 64, "none", Timings()).save(out)
    return marker_times(out)


@pytest.mark.parametrize("rate", [RATE, 22050])  # 22050: the mono samples the dance was made from, resampled
def test_clicks_land_on_their_frames_within_a_few_ms(tmp_path, rate):
    video, audio = save_markers(click_track(tmp_path / "clicks.wav", rate), tmp_path / "out.mp4")
    np.testing.assert_allclose(video, np.asarray(MARKERS) / FPS, atol=1e-6)  # the marker frames, on time
    assert len(audio) == len(MARKERS), audio
    offsets = audio - video
    assert np.abs(offsets).max() < TOLERANCE_S, f"audio is off by {1000 * offsets} ms"


def test_a_50_ms_shift_is_seen(tmp_path):
    """The check itself: a song whose clicks are 50 ms late fails it."""
    video, audio = save_markers(click_track(tmp_path / "late.wav", offset_s=0.05), tmp_path / "late.mp4")
    assert np.abs(audio - video - 0.05).max() < TOLERANCE_S
