"""train.evaluation.ballroom_sync on synthetic ballroom folders whose true offset and frame rate are known:
a dance whose limbs stop on every beat of an irregular click track, stored at 23.4 fps while
the loader assumes 25, placed 6.37 s into the song."""

import json
import os

import numpy as np
import pytest
import soundfile as sf

from generator.contract.constants import FPS, SAMPLE_RATE
from train.evaluation import ballroom_sync as bs
from train.data.datasets import ballroom_index

TRUE_FPS, TRUE_OFFSET, SONG_S, DANCE_S = 23.4, 6.37, 44.0, 24.0


def irregular_beats(seed: int) -> np.ndarray:
    """Beat times with intervals drawn from 0.42-0.62 s: only one alignment fits them."""
    rng = np.random.default_rng(seed)
    b = np.cumsum(np.r_[0.8, rng.uniform(0.42, 0.62, 200)])
    return b[b < SONG_S - 0.5]


def t_pose() -> np.ndarray:
    """23 mocap points (y up, cm, facing +z, the dancer's left at +x), as in test_datasets."""
    p = np.zeros((23, 3))
    for sx, (sh, el, fa, wr, hip, kn, an, heel, toe) in ((1.0, range(3, 12)), (-1.0, range(12, 21))):
        p[sh], p[el], p[fa], p[wr] = (sx * 20, 145, 0), (sx * 50, 145, 0), (sx * 62, 145, 0), (sx * 75, 145, 0)
        p[hip], p[kn], p[an] = (sx * 10, 95, 0), (sx * 10, 50, 0), (sx * 10, 8, 0)
        p[heel], p[toe] = (sx * 10, 3, -6), (sx * 10, 0, 14)
    p[0], p[1], p[2] = (5, 165, 0), (-5, 165, 0), (0, 110, 0)
    p[21], p[22] = p[14], p[6]
    return p


def dance_on(beats: np.ndarray, fps: float = TRUE_FPS, offset: float = TRUE_OFFSET, seconds: float = DANCE_S):
    """(skeletons (T, 23, 3), center (T, 3)): arms and one leg swing up and down, one beat per
    stroke, eased so that they stand still exactly on each beat (song time offset + k / fps)."""
    t = offset + np.arange(int(seconds * fps)) / fps
    j = np.clip(np.searchsorted(beats, t, side="right") - 1, 0, len(beats) - 2)
    p = np.clip((t - beats[j]) / (beats[j + 1] - beats[j]), 0, 1)
    stroke = 0.5 - 0.5 * np.cos(np.pi * p)  # 0 -> 1, zero speed at both ends
    g = np.where(j % 2 == 0, stroke, 1 - stroke)  # up on even beats, down on odd
    s = np.repeat(t_pose()[None], len(t), 0)
    for idx in (4, 5, 6, 22, 13, 14, 15, 21):  # elbows, forearms, wrists
        s[:, idx, 1] += 40 * g * (1 if idx in (4, 5, 6, 22) else -1)
    for idx in (9, 10, 11):  # left foot kicks forward
        s[:, idx, 2] += 30 * g
    return s, np.zeros((len(t), 3))


def write_sequence(root, name, beats, music_beats=None, **kw):
    """A DANCE_* folder: skeletons.json, config.json (the config offset is 2 s off) and a
    click track of ``music_beats`` (default ``beats``) as WAV data in audio.mp3."""
    folder = root / name
    folder.mkdir(parents=True)
    s, c = dance_on(beats, **kw)
    folder.joinpath("skeletons.json").write_text(
        json.dumps({"length": len(s), "center": c.round(3).tolist(), "skeletons": s.round(3).tolist()})
    )
    start = round((TRUE_OFFSET + 2.0) * 25)
    folder.joinpath("config.json").write_text(
        json.dumps({"start_position": start, "end_position": start + int(len(s) * 25 / TRUE_FPS)})
    )
    y = np.random.default_rng(1).normal(0, 0.003, int(SONG_S * SAMPLE_RATE))
    click = np.random.default_rng(2).normal(0, 0.5, 300) * np.exp(-np.arange(300) / 60)
    for b in beats if music_beats is None else music_beats:
        i = int(b * SAMPLE_RATE)
        y[i : i + 300] += click[: len(y[i : i + 300])]
    sf.write(folder / "audio.mp3", y.astype(np.float32), SAMPLE_RATE, format="WAV")
    return folder


def known_music(beats) -> bs.MusicTrack:
    """The music side without the tracker (which assumes a steady tempo): the true beats."""
    onset = np.zeros(int(SONG_S * FPS))
    onset[(beats * FPS).astype(int)] = 1.0
    return bs.MusicTrack(beats, 60.0 / np.median(np.diff(beats)), onset, SONG_S)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    root = tmp_path_factory.mktemp("ballroom")
    beats, other = irregular_beats(0), irregular_beats(7)
    write_sequence(root, "DANCE_C_1", beats)
    for i, seed in enumerate((7, 3, 11)):  # danced to other music
        write_sequence(root, f"DANCE_C_{i + 2}", irregular_beats(seed), music_beats=beats)
    seqs = {s.name: s for s in ballroom_index(root)}
    return root, beats, other, {n: bs.motion_track(s) for n, s in seqs.items()}


@pytest.mark.parametrize("settings", [bs.SyncSettings(), bs.SyncSettings(motion="speed", music="onset")])
def test_recovers_known_offset_and_frame_rate(synthetic, settings):
    _, beats, _, tracks = synthetic
    track = tracks["DANCE_C_1"]
    assert track.base_fps == 25.0 and track.config_offset_s == pytest.approx(TRUE_OFFSET + 2.0, abs=0.02)
    e = bs.estimate(track, known_music(beats), settings)
    assert e.offset_s == pytest.approx(TRUE_OFFSET, abs=0.04)
    assert e.fps == pytest.approx(TRUE_FPS, rel=0.003)
    assert e.confidence > 1.2
    # Fitted on the first half only, the alignment still holds.
    half = bs.estimate(track, known_music(beats), settings, frames=(0, track.frames // 2))
    assert half.offset_s == pytest.approx(TRUE_OFFSET, abs=0.06) and half.fps == pytest.approx(TRUE_FPS, rel=0.005)


def test_bas_at_the_truth_beats_the_controls(synthetic):
    _, beats, _, tracks = synthetic
    track, music = tracks["DANCE_C_1"], known_music(beats)
    true = bs.bas_at(track, music, TRUE_FPS, TRUE_OFFSET)
    assert true > 0.8
    assert bs.bas_at(track, music, TRUE_FPS, TRUE_OFFSET, shift=0.25) < true - 0.5
    assert bs.bas_at(track, music, 25.0, TRUE_OFFSET + 2.0) < true - 0.3  # the config's alignment


def test_judge_tells_a_synced_dance_from_one_danced_to_other_music(synthetic):
    _, beats, other, tracks = synthetic
    music, wrong = known_music(beats), [known_music(other)]
    good = bs.judge_sequence(tracks["DANCE_C_1"], music, bs.SyncSettings(), wrong, n_random=20)
    assert good["later_estimated"] >= good["later_shifted"] + 0.3
    assert good["later_estimated"] >= good["later_random_mean"] + 0.3
    assert good["estimated"] >= good["wrong_song"] + 0.2
    assert good["ceiling"] == pytest.approx(1.0, abs=0.1)  # a dance beat on every music beat
    assert abs(good["later_offset_change_s"]) < 0.06
    # The same search on dances that follow other beats: the in-sample peak is there (the
    # search finds one in any song), but on average the later half at the first-half
    # estimate is not 0.15 above its controls: the verdict is "no".
    margins = []
    for name in ("DANCE_C_2", "DANCE_C_3", "DANCE_C_4"):
        bad = bs.judge_sequence(tracks[name], music, bs.SyncSettings(), n_random=20)
        assert bad["estimated"] > max(bad["shifted"], bad["random_p95"])
        margins.append(bad["later_estimated"] - max(bad["later_shifted"], bad["later_random_mean"]))
    assert np.mean(margins) < 0.15


def test_estimates_cached_per_file_stamp_and_settings(synthetic, tmp_path, monkeypatch):
    root, _, _, _ = synthetic
    settings = bs.SyncSettings(motion="speed", music="onset")
    first = bs.estimate_ballroom_sync(root, tmp_path, settings, names=["DANCE_C_1"])
    e = first["DANCE_C_1"]
    assert e.offset_s == pytest.approx(TRUE_OFFSET, abs=0.05) and e.fps == pytest.approx(TRUE_FPS, rel=0.004)
    cached = json.loads((tmp_path / bs.CACHE_NAME).read_text())
    assert cached["entries"]["DANCE_C_1"]["estimate"]["offset_s"] == pytest.approx(e.offset_s)

    calls = []
    real = bs.estimate
    monkeypatch.setattr(bs, "estimate", lambda *a, **k: calls.append(1) or real(*a, **k))
    assert bs.estimate_ballroom_sync(root, tmp_path, settings, names=["DANCE_C_1"]) == first
    assert calls == []  # served from the cache
    bs.estimate_ballroom_sync(
        root, tmp_path, bs.SyncSettings(motion="speed", music="onset", sigma=0.06), names=["DANCE_C_1"]
    )
    assert len(calls) == 1  # other settings: recomputed
    cfg = root / "DANCE_C_1" / "config.json"
    st = cfg.stat()
    os.utime(cfg, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    bs.estimate_ballroom_sync(root, tmp_path, settings, names=["DANCE_C_1"])
    assert len(calls) == 2  # a changed file: recomputed


def test_bad_settings_refused():
    with pytest.raises(ValueError):
        bs.SyncSettings(motion="jerk")
    with pytest.raises(ValueError):
        bs.SyncSettings(sigma=0)
