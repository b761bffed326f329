"""Data sources for generator training: ballroom mocap conversion, the loaders, the
restricted unpickler, windows and augmentation."""

import json
import os
import pickle
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
import torch

from generator.contract.constants import BEAT, FPS, SAMPLE_RATE
from train.data.mocap import from_ballroom_mocap, mocap_to_joints3d
from generator.contract.poses import PoseSequence
from generator.contract.skeleton import DERIVED_CONFIDENCE, J
from train.data.datasets import (
    DanceClip,
    ballroom_index,
    load_aist,
    load_ballroom,
    load_openpose_folder,
    safe_unpickle,
    stratified_split,
)
from train.data.windows import Augment, ClipWindows, make_toy_clips, mirror_with_confidence, warp_window

# The shared data sits beside the checkout (../shared/data), wherever the clone is.
BALLROOM = Path(
    os.environ.get(
        "DANCE2VIDEO_BALLROOM", Path(__file__).resolve().parents[1].parent / "shared" / "data" / "dance_with_music"
    )
)


# --- ballroom mocap -> 2D ----------------------------------------------------------------


def t_pose() -> np.ndarray:
    """A T-pose in the mocap's point layout: facing +z, the dancer's left at +x, y up (cm)."""
    p = np.zeros((23, 3))
    for side, sx in (("l", 1.0), ("r", -1.0)):
        i = {"l": (3, 4, 5, 6, 7, 8, 9, 10, 11), "r": (12, 13, 14, 15, 16, 17, 18, 19, 20)}[side]
        sh, el, fa, wr, hip, kn, an, heel, toe = i
        p[sh] = (sx * 20, 145, 0)
        p[el] = (sx * 50, 145, 0)
        p[fa] = (sx * 62, 145, 0)
        p[wr] = (sx * 75, 145, 0)
        p[hip] = (sx * 10, 95, 0)
        p[kn] = (sx * 10, 50, 0)
        p[an] = (sx * 10, 8, 0)
        p[heel] = (sx * 10, 3, -6)
        p[toe] = (sx * 10, 0, 14)
    p[0], p[1], p[2] = (5, 165, 0), (-5, 165, 0), (0, 110, 0)
    p[21], p[22] = p[14], p[6]
    return p


def test_t_pose_front_view_known_pixels():
    s = t_pose()[None]
    kp, cf = from_ballroom_mocap(s, size=(200, 200), view="front", margin=0.0)
    kp, cf = kp[0], cf[0]
    # Hands (wrist + 25 % of the forearm) span 162.5 cm; ears (165) to toes (0) are taller.
    scale = 200 / 165
    assert kp[J["l_ear"], 1] == pytest.approx(0, abs=1e-3) and kp[J["l_big_toe"], 1] == pytest.approx(200, abs=1e-3)
    assert kp[J["l_hand"], 0] == pytest.approx(100 + 81.25 * scale, abs=1e-3)  # dancer's left: image right
    assert kp[J["r_hand"], 0] == pytest.approx(100 - 81.25 * scale, abs=1e-3)
    assert kp[J["l_wrist"], 0] == pytest.approx(100 + 75 * scale, abs=1e-3)
    assert kp[J["neck"]] == pytest.approx([100, kp[J["l_shoulder"], 1]], abs=1e-3)
    assert kp[J["mid_hip"], 0] == pytest.approx(100, abs=1e-3)
    assert kp[J["l_ankle"], 1] - kp[J["neck"], 1] == pytest.approx((145 - 8) * scale, abs=1e-3)  # y down
    assert kp[J["nose"], 0] == pytest.approx(100, abs=1e-3)  # facing the camera
    assert kp[J["nose"], 1] > kp[J["l_ear"], 1]  # a little below the ears
    assert cf[J["l_wrist"]] == 1.0 and cf[J["neck"]] == DERIVED_CONFIDENCE
    assert cf[J["nose"]] == DERIVED_CONFIDENCE and cf[J["l_hand"]] == DERIVED_CONFIDENCE


def test_mocap_views_and_facing():
    s = t_pose()[None]
    side, _ = from_ballroom_mocap(s, size=(200, 200), view="left")
    # Seen from the dancer's left the dancer faces image left: toes left of heels, nose left of neck.
    assert side[0, J["l_big_toe"], 0] < side[0, J["l_ankle"], 0]
    assert side[0, J["nose"], 0] < side[0, J["neck"], 0]
    assert side[0, J["l_shoulder"], 0] == pytest.approx(side[0, J["r_shoulder"], 0], abs=1e-3)
    back, _ = from_ballroom_mocap(s, size=(200, 200), view="back")
    front, _ = from_ballroom_mocap(s, size=(200, 200), view="front")
    assert back[0, J["l_wrist"], 0] == pytest.approx(200 - front[0, J["l_wrist"], 0], abs=1e-3)
    # "front" is relative to the dancer: a dancer turned 90 degrees looks the same.
    c, si = np.cos(np.pi / 2), np.sin(np.pi / 2)
    rot = np.array([[c, 0, si], [0, 1, 0], [-si, 0, c]])
    turned, _ = from_ballroom_mocap(s @ rot.T, size=(200, 200), view="front")
    np.testing.assert_allclose(turned, front, atol=1e-3)
    with pytest.raises(ValueError, match="23"):
        from_ballroom_mocap(np.zeros((2, 21, 3)))
    with pytest.raises(ValueError, match="unknown view"):
        from_ballroom_mocap(s, view="top")


def test_mocap_travel():
    s = np.repeat(t_pose()[None], 3, 0)
    centre = np.array([[0, 0, 0], [50, 0, 0], [100, 0, 0.0]])
    j, _ = mocap_to_joints3d(s, centre, travel=1.0)
    assert j[2, J["mid_hip"], 0] - j[0, J["mid_hip"], 0] == pytest.approx(100)
    j0, _ = mocap_to_joints3d(s, centre, travel=0.0)
    assert np.allclose(j0[2], j0[0])
    kp, _ = from_ballroom_mocap(s, (256, 256), center=centre, travel=1.0)
    assert kp[2, J["mid_hip"], 0] > kp[0, J["mid_hip"], 0]  # moving to its left = image right


# --- the real ballroom set (skipped when absent) -----------------------------------------


@pytest.fixture
def ballroom_data():
    """Skip without the ballroom set, but fail in CI (CI has the data), saying where it looked."""
    if not BALLROOM.is_dir():
        reason = f"ballroom data not found at {BALLROOM} (set DANCE2VIDEO_BALLROOM)"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"CI=true but {reason}")
        pytest.skip(reason)


needs_ballroom = pytest.mark.usefixtures("ballroom_data")


@needs_ballroom
def test_ballroom_index_and_split():
    seqs = ballroom_index(BALLROOM)
    assert len(seqs) == 37
    counts = {st: sum(s.style == st for s in seqs) for st in ("cha-cha", "rumba", "waltz")}
    assert counts == {"cha-cha": 4, "rumba": 7, "waltz": 26}
    for s in seqs:
        if s.style == "waltz":
            assert 5.4 < s.fps < 6.3 and 4.0 < s.span_ratio < 4.6
        else:
            assert s.fps == 25.0 and s.span_ratio < 2
    names, styles = [s.name for s in seqs], [s.style for s in seqs]
    split = stratified_split(names, styles, 0.2, seed=0)
    assert split == stratified_split(names, styles, 0.2, seed=0)
    for st in counts:
        test = [n for n, s in zip(names, styles) if s == st and split[n] == "test"]
        assert 1 <= len(test) < counts[st]


@needs_ballroom
def test_ballroom_clip_real_data():
    (clip,) = load_ballroom(BALLROOM, split=None, names=["DANCE_W_24"])
    seq = next(s for s in ballroom_index(BALLROOM) if s.name == "DANCE_W_24")
    from train.data.datasets import read_ballroom_skeletons

    assert len(read_ballroom_skeletons(seq.folder)[0]) == seq.frames == 229
    assert isinstance(clip, DanceClip) and clip.style == "waltz" and clip.song == "DANCE_W_24"
    assert clip.poses.fps == FPS and clip.features.shape == (len(clip.poses), 36)
    assert abs(len(clip) - seq.duration * FPS) <= 2
    kp, cf = clip.poses.keypoints, clip.poses.confidence
    assert (cf > 0).all() and np.isfinite(kp).all()
    # Head above the neck above the hips above the ankles in every frame (y down).
    assert (kp[:, J["nose"], 1] < kp[:, J["mid_hip"], 1]).all()
    assert (kp[:, J["mid_hip"], 1] < kp[:, J["l_ankle"], 1]).mean() > 0.99


@needs_ballroom
def test_ballroom_first_frame_faces_camera():
    from train.data.datasets import read_ballroom_skeletons

    s, _ = read_ballroom_skeletons(BALLROOM / "DANCE_C_2")
    kp, _ = from_ballroom_mocap(s[:50], view="front")
    assert (kp[:, J["l_shoulder"], 0] > kp[:, J["r_shoulder"], 0]).all()
    assert (kp[:, J["l_hip"], 0] > kp[:, J["r_hip"], 0]).all()


# --- AIST++ ---------------------------------------------------------------------------------


def _coco_pose(t: int) -> np.ndarray:
    base = np.array(
        [
            [500, 200],
            [490, 190],
            [510, 190],
            [480, 195],
            [520, 195],
            [450, 260],
            [550, 260],
            [430, 340],
            [570, 340],
            [420, 420],
            [580, 420],
            [470, 450],
            [530, 450],
            [470, 580],
            [530, 580],
            [470, 700],
            [530, 700],
        ],
        np.float32,
    )
    out = np.concatenate([base + [t, 0], np.full((17, 1), 0.9)], 1)
    return out


def _click_wav(path: Path, seconds: float) -> None:
    y = np.zeros(int(seconds * SAMPLE_RATE), np.float32)
    for k in range(0, len(y), SAMPLE_RATE // 2):
        y[k : k + 200] = 0.8 * np.hanning(200)
    y += np.random.default_rng(0).normal(0, 0.01, len(y)).astype(np.float32)
    sf.write(path, y, SAMPLE_RATE)


def _fake_aist(root: Path, with_splits: bool) -> None:
    (root / "keypoints2d").mkdir(parents=True)
    (root / "wav").mkdir()
    for name, music in (("gPO_sBM_cAll_d01_mPO0_ch01", "mPO0"), ("gLO_sBM_cAll_d02_mLO1_ch02", "mLO1")):
        kp = np.stack([np.stack([_coco_pose(t) + v * 1000 for t in range(120)]) for v in range(2)])
        (root / "keypoints2d" / f"{name}.pkl").write_bytes(
            pickle.dumps(
                {"keypoints2d": kp.astype(np.float32), "det_scores": np.ones((2, 120)), "timestamps": np.arange(120)}
            )
        )
        _click_wav(root / "wav" / f"{music}.wav", 3.0)
    if with_splits:
        (root / "splits").mkdir()
        (root / "splits" / "crossmodal_train.txt").write_text("gPO_sBM_cAll_d01_mPO0_ch01\n")
        (root / "splits" / "crossmodal_test.txt").write_text("gLO_sBM_cAll_d02_mLO1_ch02\n")


def test_aist_loader(tmp_path):
    _fake_aist(tmp_path, with_splits=True)
    (clip,) = load_aist(tmp_path, "train", view=1)
    assert clip.style == "popping" and clip.song == "mPO0"
    assert len(clip) == 60 and clip.features.shape == (60, 36)  # 2 s of poses at 30 fps
    # The expected poses written out by hand, not through from_coco17 (the converter load_aist
    # runs): _coco_pose's pixels under AIST++'s COCO-17 numbering (0 nose, 3/4 left/right ear,
    # 5/6 shoulders, 7/8 elbows, 9/10 wrists, 11/12 hips, 13/14 knees, 15/16 ankles, left
    # first); neck and mid hip the shoulders' and hips' midpoints; a hand a quarter forearm past
    # its wrist (e.g. l_wrist (420, 420) + 0.25 * ((420, 420) - (430, 340)) = (417.5, 440)).
    frame0 = {
        "nose": (500, 200),
        "l_ear": (480, 195),
        "r_ear": (520, 195),
        "neck": (500, 260),
        "l_shoulder": (450, 260),
        "r_shoulder": (550, 260),
        "l_elbow": (430, 340),
        "r_elbow": (570, 340),
        "l_wrist": (420, 420),
        "r_wrist": (580, 420),
        "l_hand": (417.5, 440),
        "r_hand": (582.5, 440),
        "mid_hip": (500, 450),
        "l_hip": (470, 450),
        "r_hip": (530, 450),
        "l_knee": (470, 580),
        "r_knee": (530, 580),
        "l_ankle": (470, 700),
        "r_ankle": (530, 700),
    }
    assert set(frame0) | {"l_big_toe", "r_big_toe"} == set(J)
    # view 1 is view 0 moved 1000 px right and down; the 60 fps clip kept at 30 fps, every
    # second frame, and _coco_pose(t) moves t px right: frame k is 1000 + 2 k px right
    expected = np.zeros((60, len(J), 2), np.float32)
    for name, (x, y) in frame0.items():
        expected[:, J[name]] = np.stack([x + 1000 + 2 * np.arange(60), np.full(60, y + 1000)], 1)
    np.testing.assert_allclose(clip.poses.keypoints, expected, atol=1e-3)  # the toes: missing, at 0
    assert np.all(clip.poses.confidence[:, [J["l_big_toe"], J["r_big_toe"]]] == 0)
    (test,) = load_aist(tmp_path, "test")
    assert test.style == "locking" and test.poses.keypoints[0, J["nose"], 0] == pytest.approx(500)
    assert len(load_aist(tmp_path, None)) == 2


def test_aist_split_without_files_is_by_song(tmp_path):
    _fake_aist(tmp_path, with_splits=False)
    train, test = load_aist(tmp_path, "train"), load_aist(tmp_path, "test")
    assert len(train) + len(test) == 2
    assert not {c.song for c in train} & {c.song for c in test}


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo owned > owned.txt",))


def test_restricted_unpickler_refuses_code(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for payload in (pickle.dumps(_Evil()), pickle.dumps({"keypoints2d": _Evil()}), b"cbuiltins\neval\n(S'1+1'\ntR."):
        with pytest.raises(pickle.UnpicklingError, match="refusing"):
            safe_unpickle(payload)
    assert not (tmp_path / "owned.txt").exists()
    (tmp_path / "keypoints2d").mkdir()
    (tmp_path / "keypoints2d" / "gPO_sBM_cAll_d01_mPO0_ch01.pkl").write_bytes(pickle.dumps(_Evil()))
    with pytest.raises(Exception, match="refusing"):
        load_aist(tmp_path, None)
    assert not (tmp_path / "owned.txt").exists()


def test_restricted_unpickler_reads_numpy_of_any_protocol():
    data = {"keypoints2d": np.arange(12, dtype=np.float32).reshape(1, 1, 4, 3), "s": np.float64(2.5)}
    for protocol in (2, 4, 5):
        out = safe_unpickle(pickle.dumps(data, protocol=protocol))
        np.testing.assert_array_equal(out["keypoints2d"], data["keypoints2d"])
        assert out["s"] == 2.5
    # numpy 1.x pickles name numpy.core, not numpy._core
    old = pickle.dumps(data, protocol=2).replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
    np.testing.assert_array_equal(safe_unpickle(old)["keypoints2d"], data["keypoints2d"])


# --- OpenPose JSON + audio folders ---------------------------------------------------------


def test_openpose_folder_loader(tmp_path):
    clip_dir = tmp_path / "clip_a"
    clip_dir.mkdir()
    toy = make_toy_clips(1, 1.5, styles=("popping",))[0]
    toy.poses.to_openpose_json(clip_dir / "openpose")
    _click_wav(clip_dir / "audio.wav", 2.0)
    (clip_dir / "style.txt").write_text("house\n")
    (tmp_path / "not_a_clip").mkdir()
    (clip,) = load_openpose_folder(tmp_path)
    assert clip.style == "house" and clip.song == "clip_a" and len(clip) == 45
    body = [J[n] for n in ("nose", "neck", "r_wrist", "l_ankle", "r_ear", "l_big_toe")]
    np.testing.assert_allclose(clip.poses.keypoints[:, body], toy.poses.keypoints[:, body], atol=2e-3)
    assert clip.features.shape == (45, 36)


# --- windows and augmentation ------------------------------------------------------------


def test_mirror_twice_is_identity():
    clip = make_toy_clips(1, 2.0, styles=("locking",))[0]
    kp, cf, _ = (*clip.poses.normalized()[:1], clip.poses.confidence, None)
    once = mirror_with_confidence(kp, cf)
    assert not np.allclose(once[0], kp)
    assert once[0][0, J["l_wrist"], 0] == pytest.approx(-kp[0, J["r_wrist"], 0])
    twice = mirror_with_confidence(*once)
    np.testing.assert_array_equal(twice[0], kp)
    np.testing.assert_array_equal(twice[1], cf)


def test_time_warp_keeps_features_and_poses_aligned():
    n = 100
    feats = np.zeros((n, 36), np.float32)
    feats[:, 0] = np.arange(n)
    feats[[10, 40], BEAT] = 1
    kp = np.zeros((n, 21, 2), np.float32)
    kp[:, :, 0] = np.arange(n)[:, None]
    cf = np.ones((n, 21), np.float32)
    f, k, c = warp_window(feats, kp, cf, start=5.0, rate=0.8, length=50)
    np.testing.assert_allclose(f[:, 0], 5.0 + 0.8 * np.arange(50), atol=1e-4)
    np.testing.assert_allclose(k[:, 3, 0], f[:, 0], atol=1e-4)
    assert list(np.flatnonzero(f[:, BEAT])) == [int((10.5 - 5) / 0.8), int((40.5 - 5) / 0.8)]


def test_windows_deterministic_augmented_and_aligned():
    clips = make_toy_clips(2, 6.0)
    n = len(clips[0])
    for c in clips:  # a marker shared by music and dance: feature 0 and the nose's x both = t
        c.features[:, 0] = np.arange(n)
        c.poses.keypoints[:, J["nose"], 0] = 128 + 0.1 * np.arange(n)
    ds = ClipWindows(
        clips, window=40, stride=20, augment=Augment(mirror=0.5, scale=(0.8, 1.2), warp=(1.2, 1.2)), seed=3
    )
    assert len(ds) == len(clips) * len(range(0, n - 40 + 1, 20))
    assert set(ds.style_to_id) == {"popping", "locking", "anime"}
    a, b = ds[5], ds[5]
    for key in a:
        assert torch.equal(a[key], b[key])
    item = ds[7]
    assert item["features"].shape == (40, 36) and item["poses"].shape == (40, 21, 2)
    t_music = item["features"][:, 0].numpy() * ds.stats.std[0] + ds.stats.mean[0]
    np.testing.assert_allclose(np.diff(t_music), 1.2, atol=1e-3)  # stretched in time
    nose = item["poses"][:, J["nose"], 0].numpy()
    slope, icpt = np.polyfit(t_music, nose, 1)  # the dance moved with it
    assert np.abs(nose - (slope * t_music + icpt)).max() < 1e-4
    ds.set_epoch(1)
    assert any(not torch.equal(ds[i]["poses"], a["poses"]) for i in (5,))
    plain = ClipWindows(clips[:4], window=40, stride=20)
    flipped = ClipWindows(clips[:4], window=40, stride=20, augment=Augment(mirror=1.0, scale=(1, 1), warp=(1, 1)))
    p, q = plain[2], flipped[2]
    torch.testing.assert_close(
        torch.from_numpy(mirror_with_confidence(p["poses"].numpy(), p["confidence"].numpy())[0]), q["poses"]
    )
    torch.testing.assert_close(p["features"], q["features"])  # the music is unchanged


def test_toy_clips_styles_differ():
    clips = make_toy_clips(2, 4.0, seed=1)
    assert clips[0].features.shape == (120, 36) and clips[0].poses.fps == FPS
    assert all(c.features[:, BEAT].sum() >= 6 for c in clips)
    again = make_toy_clips(2, 4.0, seed=1)
    np.testing.assert_array_equal(clips[4].poses.keypoints, again[4].poses.keypoints)
    motion = {c.style: np.abs(np.diff(c.poses.keypoints, axis=0)).mean(0) for c in clips[:3]}
    assert not np.allclose(motion["popping"], motion["anime"], atol=0.05)
    assert isinstance(clips[0].poses, PoseSequence) and json.dumps(clips[0].poses.meta)


def test_synthetic_loader(tmp_path):
    from generator.music import music_from_array, save_features
    from train.data.datasets import load_synthetic

    clips = make_toy_clips(2, 2.0, styles=("popping",))
    music = music_from_array(np.sin(np.arange(2 * SAMPLE_RATE) * 0.05).astype(np.float32), SAMPLE_RATE)
    items = []
    for c, split in zip(clips, ("train", "val")):
        (tmp_path / "features").mkdir(exist_ok=True)
        (tmp_path / "dances").mkdir(exist_ok=True)
        save_features(tmp_path / "features" / f"{c.song}.npz", c.features, music)
        c.poses.save(tmp_path / "dances" / f"{c.song}_popping.npz")
        items.append(
            {
                "song": c.song,
                "style": "popping",
                "split": split,
                "audio": f"songs/{c.song}.wav",
                "features": f"features/{c.song}.npz",
                "dance": f"dances/{c.song}_popping.npz",
                "beats": f"songs/{c.song}.beats.json",
            }
        )
    (tmp_path / "index.json").write_text(
        json.dumps({"kind": "dance2video-synth", "version": 1, "fps": 30, "styles": ["popping"], "items": items})
    )
    (train,) = load_synthetic(tmp_path, "train")
    (val,) = load_synthetic(tmp_path, "val")
    assert train.song == clips[0].song and val.song == clips[1].song and train.style == "popping"
    np.testing.assert_array_equal(train.features, clips[0].features)
    np.testing.assert_allclose(val.poses.keypoints, clips[1].poses.keypoints)
    assert len(load_synthetic(tmp_path, None)) == 2
    (tmp_path / "index.json").write_text("{}")
    with pytest.raises(Exception, match="index"):
        load_synthetic(tmp_path)
