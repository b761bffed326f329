"""Music loading and features on synthetic audio with known content."""

from __future__ import annotations

import numpy as np
import pytest

from generator import music
from generator.contract.constants import BEAT, CHROMA, FPS, MFCC, N_FEATURES, ONSET, PITCH, RMS, SAMPLE_RATE
from generator.contract.errors import InputError
from generator.music import (
    FeatureStats,
    load_features,
    load_music,
    music_features,
    music_from_array,
    onset_envelope,
    save_features,
    tempo_and_beats,
    track_beats,
)

SR = SAMPLE_RATE


def click_track(times, seconds, sr=SR, seed=0):
    """Short decaying noise bursts at ``times`` over faint noise (so it is not silent)."""
    rng = np.random.default_rng(seed)
    y = rng.normal(0, 1e-3, int(seconds * sr)).astype(np.float32)
    n = int(0.01 * sr)
    burst = (rng.normal(0, 1, n) * np.exp(-np.arange(n) / (0.002 * sr))).astype(np.float32)
    for t in times:
        i = int(round(t * sr))
        y[i : i + n] += burst[: len(y) - i]
    return y


def tone(freq, seconds, sr=SR, amp=0.3):
    t = np.arange(int(seconds * sr)) / sr
    return (amp * np.sin(2 * np.pi * freq * t)).astype(np.float32)


@pytest.fixture(scope="module")
def clicks_120():
    times = np.arange(0.5, 10.0, 0.5)  # 120 BPM, one click every 15 frames
    m = music_from_array(click_track(times, 10.5), SR)
    return times, m, music_features(m)


def test_features_shape_and_length(clicks_120):
    _, m, f = clicks_120
    assert f.shape == (m.n_frames(), N_FEATURES) == (315, 36)
    assert f.dtype == np.float32 and np.isfinite(f).all()
    for seconds in (1.0, 1.51, 2.49):
        mm = music_from_array(click_track([0.3], seconds), SR)
        assert music_features(mm).shape[0] == mm.n_frames() == int(round(seconds * FPS))


def test_click_track_gives_beats_at_its_tempo(clicks_120):
    times, _, f = clicks_120
    tempo, beat_times = track_beats(f[:, ONSET])
    assert tempo == pytest.approx(120.0, rel=0.03)
    flagged = np.flatnonzero(f[:, BEAT] > 0.5)
    assert np.all(np.abs(np.diff(flagged) - 15) <= 1)  # inter-beat interval within a frame
    assert len(flagged) >= len(times) - 2
    click_frames = np.floor(times * FPS).astype(int)
    assert all(np.min(np.abs(click_frames - b)) <= 1 for b in flagged)
    assert np.allclose(music.beats_from_features(f), (flagged + 0.5) / FPS)


def test_click_lands_in_its_frame():
    t = (60 + 0.3) / FPS  # a third into frame 60
    f = music_features(music_from_array(click_track([t], 4.0), SR))
    assert int(np.argmax(f[:, ONSET])) == 60
    assert int(np.argmax(f[:, RMS])) in (60, 61)


def test_onset_envelope_and_tempo_and_beats_match_features(clicks_120):
    _, m, f = clicks_120
    assert np.allclose(onset_envelope(m), f[:, ONSET])
    tempo, beats = tempo_and_beats(m)
    assert tempo == pytest.approx(120.0, rel=0.03)
    assert np.allclose(beats, music.beats_from_features(f))


@pytest.mark.parametrize("freq,midi,pitch_class", [(440.0, 69, 9), (261.63, 60, 0), (155.56, 51, 3)])
def test_pure_tone_pitch_and_chroma(freq, midi, pitch_class):
    f = music_features(music_from_array(tone(freq, 2.0), SR))
    inner = f[5:-5]
    assert np.median(inner[:, PITCH]) * 127 == pytest.approx(midi, abs=0.1)
    assert np.mean(np.argmax(inner[:, CHROMA], axis=1) == pitch_class) > 0.95
    assert np.allclose(inner[:, CHROMA].max(axis=1), 1.0)  # each frame scaled to max 1
    assert np.allclose(inner[:, RMS], 0.1, rtol=0.02)  # RMS-normalized to 0.1


def test_louder_copy_gives_same_features():
    y = click_track([0.5, 1.0, 1.5], 2.0) + tone(330, 2.0, amp=0.05)
    a = music_features(music_from_array(y, SR))
    b = music_features(music_from_array(8 * y, SR))
    assert np.allclose(a, b, atol=2e-3)


def test_chunk_seams_match_unchunked_run(monkeypatch):
    wobble = 1 + 0.5 * np.sin(np.linspace(0, 20, 10 * SR)).astype(np.float32)
    y = click_track(np.arange(0.4, 9.5, 0.45), 10.0) + tone(220, 10.0, amp=0.05) * wobble
    m = music_from_array(y, SR)
    whole = music_features(m)
    monkeypatch.setattr(music, "CHUNK_SECONDS", 2.0)
    chunked = music_features(m)
    scale = np.abs(whole).max(axis=0) + 1e-6
    assert np.max(np.abs(chunked - whole) / scale) < 1e-4


def test_stereo_and_other_rates_are_mixed_and_resampled():
    y = tone(440, 2.0, sr=44100)
    stereo = np.stack([y, 0.5 * y], axis=1)
    m = music_from_array(stereo, 44100)
    assert m.sample_rate == SR and m.duration == pytest.approx(2.0, abs=1e-3)
    assert np.sqrt(np.mean(m.samples.astype(np.float64) ** 2)) == pytest.approx(0.1, rel=1e-4)
    copy = stereo.copy()
    music_from_array(copy[:, 0], 44100)
    assert np.array_equal(copy, stereo)  # caller's array untouched
    f32 = tone(440, 1.5)
    before = f32.copy()
    music_from_array(f32, SR)
    assert np.array_equal(f32, before)


@pytest.mark.parametrize(
    "samples,problem",
    [
        (np.zeros(3 * SR, np.float32), "silent"),
        (tone(440, 0.5), "too short"),
        (np.full(2 * SR, np.nan, np.float32), "NaN"),
        (np.zeros(0, np.float32), "no samples"),
    ],
)
def test_bad_arrays_rejected(samples, problem):
    with pytest.raises(InputError, match=problem):
        music_from_array(samples, SR, source="song.wav")


def _write(path, y, sr):
    suffix = path.suffix
    if suffix in (".wav", ".flac", ".ogg", ".mp3"):
        import soundfile as sf

        fmt = {".wav": "WAV", ".flac": "FLAC", ".ogg": "OGG", ".mp3": "MP3"}[suffix]
        sf.write(str(path), y, sr, format=fmt)
    else:  # .m4a: AAC in MP4, via PyAV
        import av

        with av.open(str(path), "w", format="mp4") as c:
            s = c.add_stream("aac", rate=sr)
            s.layout = "mono"
            for i in range(0, len(y), 1024):
                fr = av.AudioFrame.from_ndarray(y[None, i : i + 1024].copy(), format="flt", layout="mono")
                fr.sample_rate, fr.pts = sr, i
                for p in s.encode(fr):
                    c.mux(p)
            for p in s.encode(None):
                c.mux(p)


@pytest.mark.parametrize("suffix", [".wav", ".flac", ".ogg", ".mp3", ".m4a"])
def test_decodes_common_formats(tmp_path, suffix):
    path = tmp_path / f"a4{suffix}"
    _write(path, tone(440, 2.0, sr=44100), 44100)
    m = load_music(path)
    assert m.sample_rate == SR and m.source == str(path)
    assert m.duration == pytest.approx(2.0, abs=0.08)  # codecs may pad a frame
    f = music_features(m)
    assert np.median(f[10:-10, PITCH]) * 127 == pytest.approx(69, abs=0.15)


def _bad_file(tmp_path, kind):
    path = tmp_path / f"{kind}.mp3"
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "text":
        path.write_text("this is not a song\n" * 50)
    elif kind == "garbage":
        path.write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    elif kind == "silent":
        path = tmp_path / "silent.wav"
        _write(path, np.zeros(2 * SR, np.float32), SR)
    elif kind == "short":
        path = tmp_path / "short.flac"
        _write(path, tone(440, 0.4), SR)
    elif kind == "nan":
        path = tmp_path / "nan.wav"
        import soundfile as sf

        sf.write(str(path), np.full(2 * SR, np.nan, np.float32), SR, subtype="FLOAT")
    elif kind == "missing":
        pass
    return path


@pytest.mark.parametrize(
    "kind,problem",
    [
        ("empty", "empty"),
        ("text", "not a readable audio"),
        ("garbage", "not a readable audio|no audio|cannot be decoded"),
        ("silent", "silent"),
        ("short", "too short"),
        ("nan", "NaN"),
        ("missing", "not found"),
    ],
)
def test_bad_files_rejected_naming_the_file(tmp_path, kind, problem):
    path = _bad_file(tmp_path, kind)
    with pytest.raises(InputError, match=problem) as err:
        load_music(path)
    assert str(err.value).startswith(str(path) + ": ") and "\n" not in str(err.value)


def test_features_file_round_trip(tmp_path, clicks_120):
    _, m, f = clicks_120
    out = tmp_path / "f.npz"
    save_features(out, f, m)
    assert np.array_equal(load_features(out), f)
    with np.load(out) as z:
        assert float(z["fps"]) == FPS and np.allclose(z["beats"], music.beats_from_features(f))
    (tmp_path / "bad.npz").write_text("nope")
    with pytest.raises(InputError, match="bad.npz"):
        load_features(tmp_path / "bad.npz")
    np.savez(tmp_path / "wrong.npz", features=np.zeros((10, 5), np.float32))
    with pytest.raises(InputError, match="36"):
        load_features(tmp_path / "wrong.npz")


def test_feature_stats_standardise_and_round_trip(clicks_120):
    _, _, f = clicks_120
    stats = FeatureStats.fit([f[:100], f[100:]])
    z = stats.apply(f)
    keep = [c for c in range(N_FEATURES) if c != BEAT and f[:, c].std() > 1e-4]
    assert np.allclose(z[:, keep].mean(0), 0, atol=1e-4) and np.allclose(z[:, keep].std(0), 1, atol=1e-3)
    assert np.array_equal(z[:, BEAT], f[:, BEAT])  # the beat flag stays 0/1
    back = FeatureStats.from_tensors(stats.to_tensors())
    assert np.array_equal(back.mean, stats.mean) and np.array_equal(back.std, stats.std)
    assert np.isfinite(FeatureStats.fit([f[:, :] * 0]).apply(f)).all()


def test_mfcc_columns_vary_with_timbre():
    a = music_features(music_from_array(tone(220, 1.5), SR))[:, MFCC]
    b = music_features(music_from_array(np.random.default_rng(0).normal(0, 0.1, int(1.5 * SR)), SR))[:, MFCC]
    assert np.linalg.norm(a.mean(0) - b.mean(0)) > 10


def test_truncated_mp3_decodes_what_is_there_and_says_so(tmp_path, caplog):
    """Half of an mp3 whose header (Xing) declares 5 s: libsndfile's short reads must not be
    padded with stale samples (soundfile.blocks did: 5.0 s with repeated audio)."""
    import soundfile as sf

    sr = 22050
    t = np.arange(5 * sr) / sr
    chirp = (0.3 * np.sin(2 * np.pi * (200 * t + 80 * t**2))).astype(np.float32)  # 200 -> 1000 Hz
    whole = tmp_path / "whole.mp3"
    sf.write(str(whole), np.stack([chirp, chirp], 1), sr, format="MP3")
    data = whole.read_bytes()
    cut = tmp_path / "cut.mp3"
    cut.write_bytes(data[: len(data) // 2])
    assert sf.info(str(cut)).duration == pytest.approx(5.0, abs=0.05)  # the header still says 5 s
    full = load_music(whole)
    assert full.duration == pytest.approx(5.0, abs=0.05) and full.notes == ()
    with caplog.at_level("WARNING", logger="dance2video"):
        m = load_music(cut)
    assert 2.0 < m.duration < 2.8
    assert len(m.notes) == 1 and "truncated" in m.notes[0] and "5.00 s" in m.notes[0]
    assert any("truncated" in r.getMessage() and str(cut) in r.getMessage() for r in caplog.records)
    # What is there is the song's start, sample for sample as the whole file decodes it.
    n = len(m.samples) - sr // 4
    a, b = m.samples[:n] / m.gain, full.samples[:n] / full.gain
    assert np.abs(a - b).max() < 1e-3
