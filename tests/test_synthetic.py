"""The synthetic world: songs with true beats, a rule-based choreographer in three styles
and a drawn dancer (the issue's "Done means" checks, on small sets)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from train.evaluation import metrics
from generator.music import music_features, tempo_and_beats, load_features
from generator.contract.poses import PoseSequence
from generator.contract.skeleton import J, normalize
from train.data.synthetic.body import FLOOR_FRACTION, HEIGHT_FRACTION, P, bone_lengths, forward, NEUTRAL
from train.data.synthetic.choreography import MAX_STEP, choreograph, choreograph_params
from train.data.synthetic.dancer import APPEARANCES, draw_dancer
from train.data.synthetic.moves import STYLES
from train.data.synthetic.music import make_song

SIZE = (256, 256)


@pytest.fixture(scope="module")
def songs():
    """(song, features) for a few songs spanning slow to fast tempos."""
    out = []
    for seed, tempo in ((11, 60 * 30 / 21), (12, 60 * 30 / 16), (13, 60 * 30 / 12)):
        song = make_song(seed, 16.0, tempo=tempo)
        out.append((song, music_features(song.music())))
    return out


@pytest.fixture(scope="module")
def dances(songs):
    return [
        [choreograph(F, style, seed=100 * i + k) for k, style in enumerate(STYLES)] for i, (_, F) in enumerate(songs)
    ]


def test_song_is_deterministic_and_has_bars():
    a, b = make_song(5, 6.0), make_song(5, 6.0)
    assert np.array_equal(a.samples, b.samples) and a.samples.dtype == np.float32
    assert not np.array_equal(a.samples, make_song(6, 6.0).samples)
    assert 80 <= a.tempo <= 160
    period = 60 / a.tempo
    assert np.allclose(np.diff(a.beats), period)
    assert np.allclose(a.downbeats, a.beats[::4][: len(a.downbeats)])
    assert abs(np.abs(a.samples).max() - 0.9) < 1e-3
    info = a.beats_json()
    assert info["beats"][0] == pytest.approx(a.beats[0], abs=1e-4) and len(info["downbeats"]) == len(a.downbeats)


def test_sections_differ_in_loudness():
    song = make_song(3, 40.0)
    rms = {}
    for start, stop, name, _ in song.sections:
        seg = song.samples[int(start * song.sample_rate) : int(stop * song.sample_rate)]
        rms.setdefault(name, []).append(np.sqrt(np.mean(seg**2)))
    assert "chorus" in rms and "verse" in rms
    assert np.mean(rms["chorus"]) > 1.3 * np.mean(rms["verse"])


def test_beats_found_by_the_project_tracker_within_50ms(songs):
    for song, _ in songs:
        _, found = tempo_and_beats(song.music())
        true = song.beats[(song.beats > 1.0) & (song.beats < song.duration - 1.0)]
        miss = np.abs(true[:, None] - found[None, :]).min(axis=1)
        assert np.mean(miss <= 0.05) >= 0.95, (song.tempo, np.round(miss, 3))


def test_dance_beats_align_with_music_far_above_half_beat_shift(songs, dances):
    for (song, F), per_style in zip(songs, dances):
        music = metrics.music_beats(F)
        half = 0.5 * 60 / song.tempo
        for dance in per_style:
            found = metrics.dance_beats(dance)
            aligned = metrics.beat_align_score(music, found)
            shifted = metrics.beat_align_score(music, found + half)
            assert aligned > 0.65 and aligned > shifted + 0.45, (dance.style, song.tempo, aligned, shifted)


def motion_histogram(dance: PoseSequence) -> np.ndarray:
    """Simple motion statistics: per-joint histograms of speed and acceleration."""
    kp, _, _ = normalize(dance.keypoints, dance.confidence)
    speed = np.linalg.norm(np.diff(kp, axis=0), axis=-1) * dance.fps
    accel = np.linalg.norm(np.diff(kp, 2, axis=0), axis=-1) * dance.fps**2
    out = []
    for x, edges in ((speed, np.geomspace(0.01, 10, 13)), (accel, np.geomspace(0.3, 300, 13))):
        for j in range(x.shape[1]):
            out.append(np.histogram(np.clip(x[:, j], edges[0], edges[-1]), edges)[0] / len(x))
    return np.concatenate(out)


def test_a_plain_classifier_tells_the_styles_apart_on_unseen_songs(dances):
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    def dataset(song_seeds, dancer_seed, seconds):
        X, y = [], []
        for k in song_seeds:
            F = music_features(make_song(k, seconds).music())
            for s, style in enumerate(STYLES):
                X.append(motion_histogram(choreograph(F, style, seed=dancer_seed + 10 * k + s)))
                y.append(s)
        return np.array(X), np.array(y)

    X_train, y_train = dataset(range(300, 312), 0, 8.0)
    X_new, y_new = dataset(range(400, 404), 77, 10.0)  # unseen songs and dancers
    X_test = np.concatenate([X_new, [motion_histogram(d) for per_style in dances for d in per_style]])
    y_test = np.concatenate([y_new, [STYLES.index(d.style) for per_style in dances for d in per_style]])
    clf = make_pipeline(StandardScaler(), LogisticRegression(max_iter=3000, C=0.5)).fit(X_train, y_train)
    assert len(y_test) == 21 and np.mean(clf.predict(X_test) == y_test) >= 0.95


def test_bones_keep_their_length_and_joints_move_plausibly(dances):
    height = HEIGHT_FRACTION * SIZE[1]
    for per_style in dances:
        for dance in per_style:
            dance.validate()
            lengths = bone_lengths(dance.keypoints)
            spread = (lengths.max(0) - lengths.min(0)) / lengths.mean(0)
            assert spread.max() < 0.02, dance.style
            step = np.linalg.norm(np.diff(dance.keypoints, axis=0), axis=-1).max() / height
            assert step <= MAX_STEP * 1.001, (dance.style, step)
            assert np.isfinite(dance.keypoints).all()
            inside = (dance.keypoints >= -0.05 * SIZE[0]) & (dance.keypoints <= 1.05 * SIZE[0])
            assert inside.mean() > 0.99


def test_feet_stay_on_the_floor_unless_jumping(songs):
    F = songs[1][1]
    for style in STYLES:
        q, dancer, _ = choreograph_params(F, style, seed=4, size=SIZE)
        kp = forward(q, dancer.body, SIZE)
        feet = [J["r_ankle"], J["l_ankle"], J["r_big_toe"], J["l_big_toe"]]
        gap = FLOOR_FRACTION * SIZE[1] - kp[:, feet, 1].max(axis=1)
        grounded = q[:, P["lift"]] <= 1e-6
        assert np.abs(gap[grounded]).max() < 0.05
        assert (gap[~grounded] > 0).all()
        if style == "anime":
            assert (~grounded).any(), "anime dancers hop"


def test_motion_follows_the_music_intensity(songs, dances):
    for (_, F), per_style in zip(songs, dances):
        for dance in per_style:
            assert metrics.intensity_correlation(F, dance) > 0.3, dance.style


def test_every_dancer_is_different(songs):
    F = songs[0][1]
    a, b = choreograph(F, "locking", seed=1), choreograph(F, "locking", seed=2)
    assert not np.allclose(bone_lengths(a.keypoints[:1]), bone_lengths(b.keypoints[:1]), rtol=0.01)
    assert a.meta["moves"] != b.meta["moves"]
    again = choreograph(F, "locking", seed=1)
    assert np.array_equal(a.keypoints, again.keypoints)


def test_drawn_dancer_is_deterministic_and_appearances_differ():
    q = np.tile(NEUTRAL, (1, 1))
    q[0, P["r_shoulder"]], q[0, P["l_elbow"]] = 120, 60
    kp = forward(q, size=SIZE)[0]
    cf = np.ones(21, np.float32)
    images = {}
    for name in APPEARANCES:
        image, mask = draw_dancer(kp, cf, name, SIZE, return_mask=True)
        again = draw_dancer(kp, cf, name, SIZE)
        assert image.shape == (256, 256, 3) and image.dtype == np.uint8 and np.array_equal(image, again)
        # The mask covers the figure (the torso's middle), not the room's corners.
        mid = ((kp[J["neck"]] + kp[J["mid_hip"]]) / 2).astype(int)
        assert mask[mid[1], mid[0]] == 255 and mask[:20, :20].max() == 0
        assert 0.03 < (mask > 127).mean() < 0.3
        images[name] = image.astype(np.int16)
    assert len(APPEARANCES) >= 4
    names = list(images)
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            assert np.abs(images[names[i]] - images[names[j]]).mean() > 5, (names[i], names[j])
    # Another pose, other pixels; a missing joint leaves its limbs out without failing.
    moved = kp.copy()
    moved[J["r_wrist"]] += 20
    assert not np.array_equal(draw_dancer(moved, cf, "ava", SIZE), draw_dancer(kp, cf, "ava", SIZE))
    cf[J["l_elbow"]] = 0
    draw_dancer(kp, cf, "ava", (128, 96))


def test_synth_command_writes_the_data_set_layout(tmp_path):
    from train.cli import main

    out = tmp_path / "synth"
    assert (
        main(
            [
                "synth",
                "--out",
                str(out),
                "--songs",
                "2",
                "--seconds",
                "4",
                "--dancer-frames",
                "6",
                "--dancer",
                "ben",
                "--seed",
                "3",
            ]
        )
        == 0
    )
    index = json.loads((out / "index.json").read_text())
    assert index["kind"] == "dance2video-synth" and index["styles"] == list(STYLES)
    assert len(index["items"]) == 6 and {i["split"] for i in index["items"]} == {"train", "val"}
    for item in index["items"]:
        features = load_features(out / item["features"])
        dance = PoseSequence.load(out / item["dance"])
        assert dance.style == item["style"] and len(dance) == len(features) and dance.size == SIZE
        beats = json.loads((out / item["beats"]).read_text())
        assert beats["tempo"] > 0 and beats["beats"] and (out / item["audio"]).is_file()
    dancer = out / "dancer"
    poses = PoseSequence.load(dancer / "poses.npz")
    assert len(poses) == 6 and len(list((dancer / "frames").glob("*.png"))) == 6
    assert len(list((dancer / "masks").glob("*.png"))) == 6 and (dancer / "background.png").is_file()
    meta = json.loads((dancer / "meta.json").read_text())
    assert meta["fps"] == 30 and meta["size"] == [256, 256] and meta["appearance"] == "ben"
    # Bad input: one line, exit 2, nothing written.
    assert main(["synth", "--out", str(tmp_path / "bad"), "--songs", "0", "--dancer-frames", "0"]) == 2
    assert not (tmp_path / "bad").exists()
