"""generator.spectral and generator.beats (the numpy re-implementations of librosa's
algorithms) on signals whose answers are known."""

from __future__ import annotations

import numpy as np
import pytest

from generator import beats, spectral

SR = 22050


def sine(freq, seconds=1.0, sr=SR, amp=0.5):
    return (amp * np.sin(2 * np.pi * freq * np.arange(int(seconds * sr)) / sr)).astype(np.float32)


def test_frames_are_centred():
    y = np.arange(10, dtype=np.float32)
    f = spectral.frame_view(y, 4, 3, 2)
    assert f.shape == (1 + (10 + 4 - 4) // 3, 4)
    assert np.array_equal(f[0], [0, 0, 0, 1]) and np.array_equal(f[1], [1, 2, 3, 4])


def test_power_spectrogram_peak_and_parseval():
    y = sine(1000, 0.5)
    S = spectral.power_spectrogram(y, 2048, 735)
    assert S.shape == (1025, 1 + len(y) // 735)
    peak_hz = np.argmax(S[:, 7]) * SR / 2048
    assert abs(peak_hz - 1000) < SR / 2048
    # Parseval on one full frame: sum |X|^2 = N sum (x w)^2 (one-sided: double the interior bins).
    frame = spectral.frame_view(y, 2048, 735, 1024)[7] * spectral.hann(2048)
    two_sided = S[0, 7] + 2 * S[1:-1, 7].sum() + S[-1, 7]
    assert two_sided == pytest.approx(2048 * np.sum(frame.astype(np.float64) ** 2), rel=1e-4)


def test_mel_filters_have_unit_area():
    fb = spectral.mel_filterbank(SR, 2048, 128)
    assert fb.shape == (128, 1025) and (fb >= 0).all()
    area = fb.sum(axis=1) * SR / 2048  # Slaney normalization: each triangle has area 1 (Hz)
    assert np.allclose(area[5:-5], 1.0, rtol=0.05)
    centres = np.argmax(fb, axis=1)
    assert np.all(np.diff(centres) >= 0)


def test_dct_is_orthonormal():
    d = spectral.dct_matrix(128, 128)
    assert np.allclose(d @ d.T, np.eye(128), atol=1e-5)
    x = np.ones(128, np.float32)
    assert spectral.dct_matrix(20, 128) @ x == pytest.approx([np.sqrt(128)] + [0] * 19, abs=1e-4)


def test_rms_of_a_sine():
    r = spectral.rms(sine(28 * SR / 2048, 1.0, amp=0.8), 2048, 735)  # whole periods a frame
    assert np.allclose(r[3:-3], 0.8 / np.sqrt(2), rtol=1e-3)
    assert r[0] < r[5]  # the zero-padded edge frame is quieter


@pytest.mark.parametrize("freq", [82.4, 220.0, 659.3, 1760.0])
def test_yin_finds_the_fundamental(freq):
    f0 = spectral.yin(sine(freq, 0.6), 65, 2093, SR, 2048, 735)
    assert np.median(f0[2:-2]) == pytest.approx(freq, rel=0.006)  # a tenth of a semitone


def test_yin_prefers_fundamental_over_harmonics():
    y = sine(200, 0.6, amp=0.2) + sine(400, 0.6, amp=0.5) + sine(600, 0.6, amp=0.3)
    assert np.median(spectral.yin(y, 65, 2093, SR, 2048, 735)[2:-2]) == pytest.approx(200, rel=0.01)


def test_cqt_peaks_at_the_note():
    sr, hop = 23040, 768
    y = sine(440.0, 2.0, sr=sr)
    C = spectral.cqt_magnitude(y, sr, hop, fmin=32.703195662574764)
    assert C.shape == (84, 1 + len(y) // hop)
    assert np.argmax(np.median(C[:, 10:-10], axis=1)) == 45  # A4 is 45 semitones above C1
    chroma = spectral.chroma_from_cqt(C)
    assert np.all(np.argmax(chroma[:, 10:-10], axis=0) == 9)  # pitch class A
    with pytest.raises(ValueError, match="divisible"):
        spectral.cqt_magnitude(y, sr, 735, fmin=32.7)


def test_onset_strength_is_delayed_positive_flux():
    log_mel = np.zeros((4, 10), np.float32)
    log_mel[:, 5:] = 10.0  # a step at frame 5
    env = spectral.onset_strength(log_mel, n_fft=2048, hop=735)
    assert env.shape == (10,) and env[6] == pytest.approx(10.0)  # shifted by one frame, as librosa
    assert np.count_nonzero(env) == 1


def impulse_train(period, n=900, start=10):
    onset = np.zeros(n, np.float32)
    onset[start::period] = 1.0
    return onset + 0.01


@pytest.mark.parametrize("period,bpm", [(18, 100.0), (15, 120.0), (12, 150.0)])
def test_tempo_and_beats_of_an_impulse_train(period, bpm):
    onset = impulse_train(period)
    assert beats.estimate_tempo(onset, 30.0) == pytest.approx(bpm, rel=1e-6)
    tempo, frames = beats.beat_track(onset, 30.0)
    assert tempo == pytest.approx(bpm)
    assert np.all(np.diff(frames) == period)
    assert np.all((frames - 10) % period == 0) and len(frames) >= 900 // period - 3


def test_beat_tracker_bridges_a_missing_beat_and_handles_silence():
    onset = impulse_train(15)
    onset[10 + 15 * 20] = 0.01  # one beat with no onset
    _, frames = beats.beat_track(onset, 30.0)
    assert 10 + 15 * 20 in frames
    assert beats.beat_track(np.zeros(100, np.float32), 30.0) == (0.0, pytest.approx(np.zeros(0)))


def test_tempo_from_beats_ignores_skipped_beats():
    times = np.arange(40) * 60 / 124
    times = np.delete(times, [7, 20])
    assert beats.tempo_from_beats(times, 120.0) == pytest.approx(124.0, rel=1e-6)
    assert beats.tempo_from_beats(times[:3], 120.0) == 120.0
