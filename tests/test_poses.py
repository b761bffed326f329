"""PoseSequence: file round trips, resampling, gap filling, smoothing, validation."""

from __future__ import annotations

import json

import numpy as np
import pytest

from generator.contract.errors import InputError
from generator.contract.poses import PoseSequence
from generator.contract.skeleton import J, N_JOINTS


def moving_path(seconds: np.ndarray, seed=0) -> np.ndarray:
    """Every joint on its own smooth path (slow sines) at the given times: (len, 21, 2)."""
    t = np.asarray(seconds, np.float64)[:, None]
    base = np.random.default_rng(seed).uniform(40, 200, (1, N_JOINTS, 2))
    phase = np.linspace(0, 3, N_JOINTS)[None, :]
    return base + np.stack([20 * np.sin(2 * np.pi * 0.5 * t + phase), 10 * np.cos(2 * np.pi * 0.3 * t + phase)], -1)


def moving_sequence(T=60, fps=30.0, seed=0):
    """``moving_path`` sampled at ``fps``, all confidences 0.9."""
    kp = moving_path(np.arange(T) / fps, seed)
    return PoseSequence(
        kp.astype(np.float32),
        np.full((T, N_JOINTS), 0.9, np.float32),
        fps,
        (256, 240),
        style="popping",
        meta={"source": "test", "n": 3},
    )


def test_npz_round_trip(tmp_path):
    seq = moving_sequence()
    seq.confidence[5, J["l_hand"]] = 0
    path = tmp_path / "p.npz"
    seq.save(path)
    back = PoseSequence.load(path)
    assert np.array_equal(back.keypoints, seq.keypoints) and np.array_equal(back.confidence, seq.confidence)
    assert back.fps == 30.0 and back.size == (256, 240) and back.style == "popping"
    assert back.meta == {"source": "test", "n": 3}
    assert not list(tmp_path.glob(".*"))  # no temporary left behind


def test_openpose_json_round_trip(tmp_path):
    seq = moving_sequence(T=5)
    seq.confidence[2, J["r_big_toe"]] = 0
    seq.keypoints[2, J["r_big_toe"]] = 0
    folder = tmp_path / "json"
    seq.to_openpose_json(folder)
    files = sorted(folder.glob("*_keypoints.json"))
    assert len(files) == 5
    data = json.loads(files[0].read_text())
    assert len(data["people"][0]["pose_keypoints_2d"]) == 75
    back = PoseSequence.from_openpose_json(folder, fps=30.0, size=(256, 240))
    # Hands are not BODY_25 joints: they come back derived from the forearm.
    body = [j for j in range(N_JOINTS) if j not in (J["r_hand"], J["l_hand"])]
    assert np.allclose(back.keypoints[:, body], seq.keypoints[:, body], atol=1e-3)
    assert np.allclose(back.confidence[:, body], seq.confidence[:, body], atol=1e-3)
    assert back.confidence[2, J["r_big_toe"]] == 0


def test_openpose_keeps_the_most_confident_person(tmp_path):
    folder = tmp_path / "op"
    folder.mkdir()
    weak = np.zeros((25, 3))
    weak[:, :2], weak[:, 2] = 10, 0.2
    strong = np.zeros((25, 3))
    strong[:, :2], strong[:, 2] = 99, 0.9
    people = [{"pose_keypoints_2d": weak.ravel().tolist()}, {"pose_keypoints_2d": strong.ravel().tolist()}]
    (folder / "000_keypoints.json").write_text(json.dumps({"people": people}))
    (folder / "001_keypoints.json").write_text(json.dumps({"people": []}))  # nobody: all missing
    seq = PoseSequence.from_openpose_json(folder)
    assert np.allclose(seq.keypoints[0, J["neck"]], 99) and seq.confidence[1].max() == 0
    (folder / "002_keypoints.json").write_text("{not json")
    with pytest.raises(InputError, match="002_keypoints.json"):
        PoseSequence.from_openpose_json(folder)
    with pytest.raises(InputError, match="not found"):
        PoseSequence.from_openpose_json(tmp_path / "absent")


def test_resample_30_25_30_keeps_smooth_motion():
    seq = moving_sequence(T=90)
    down = seq.resample(25.0)
    assert down.fps == 25.0 and len(down) == 75
    # 25 fps frame k is at k/25 s: frame 12 (0.48 s) lies 0.4 of the way from 30 fps frame 14 to 15,
    want = seq.keypoints[14] * 0.6 + seq.keypoints[15] * 0.4
    assert np.allclose(down.keypoints[12], want, atol=1e-4)
    # and every frame lies on the joints' own paths at its time (linear interpolation of these
    # sines errs < 0.03 px; half a frame off in time would be ~1 px).
    assert np.abs(down.keypoints - moving_path(np.arange(75) / 25.0)).max() < 0.05
    back = down.resample(30.0)
    assert len(back) == 90
    assert np.abs(back.keypoints[:-6] - seq.keypoints[:-6]).max() < 0.5  # px, on ~20 px motions
    assert seq.resample(30.0, n_frames=10).keypoints.shape == (10, N_JOINTS, 2)


def test_resample_drops_joints_missing_on_either_side():
    seq = moving_sequence(T=30)
    seq.confidence[10, J["nose"]] = 0
    out = seq.resample(60.0)
    assert out.confidence[20, J["nose"]] == 0 and out.confidence[19, J["nose"]] == 0
    assert out.confidence[22, J["nose"]] > 0
    with pytest.raises(ValueError):
        seq.resample(0)


def test_fill_gaps_interpolates_short_runs_only():
    seq = moving_sequence(T=40)
    seq.keypoints[:, J["nose"]] = np.arange(40)[:, None] * np.array([1.0, 2.0])
    seq.confidence[10:13, J["nose"]] = 0  # 3 missing frames
    seq.confidence[20:35, J["nose"]] = 0  # 15 missing frames: too long
    seq.confidence[0:2, J["neck"]] = 0  # at the start: no left neighbour
    out = seq.fill_gaps(max_gap=5)
    assert np.allclose(out.keypoints[10:13, J["nose"]], np.arange(10, 13)[:, None] * np.array([1.0, 2.0]))
    assert np.allclose(out.confidence[10:13, J["nose"]], 0.45)
    assert np.all(out.confidence[20:35, J["nose"]] == 0)
    assert np.all(out.confidence[0:2, J["neck"]] == 0)


def test_smooth_reduces_jitter_and_ignores_missing():
    rng = np.random.default_rng(1)
    seq = moving_sequence(T=120)
    noisy = seq.replace(seq.keypoints + rng.normal(0, 3, seq.keypoints.shape).astype(np.float32))
    noisy.confidence[50, J["l_knee"]] = 0
    noisy.keypoints[50, J["l_knee"]] = 0  # a missing joint must not pull to 0
    out = noisy.smooth(2.0)
    err_before = np.abs(noisy.keypoints - seq.keypoints)[5:-5].mean()
    err_after = np.abs(out.keypoints - seq.keypoints)[5:-5].mean()
    assert err_after < 0.6 * err_before
    assert np.abs(out.keypoints[49, J["l_knee"]] - seq.keypoints[49, J["l_knee"]]).max() < 6
    assert out.confidence[50, J["l_knee"]] == 0 and np.all(out.keypoints[50, J["l_knee"]] == 0)
    assert np.array_equal(noisy.smooth(0).keypoints, noisy.keypoints)


def test_mirrored_slice_normalized():
    seq = moving_sequence(T=20)
    m = seq.mirrored()
    assert np.allclose(m.keypoints[:, J["l_wrist"], 0], 255 - seq.keypoints[:, J["r_wrist"], 0])
    assert np.allclose(m.mirrored().keypoints, seq.keypoints)
    part = seq.slice(5, 9)
    assert len(part) == 4 and np.array_equal(part.keypoints, seq.keypoints[5:9]) and part.style == "popping"
    normed, centre, scale = seq.normalized()
    assert normed.shape == seq.keypoints.shape and scale > 0 and centre.shape == (2,)


def _with_nan(s):
    s.keypoints[3, 4, 0] = np.nan


BROKEN = {
    "NaN": _with_nan,
    "shape": lambda s: setattr(s, "keypoints", s.keypoints[:, :, :1]),
    "17 joints": lambda s: setattr(s, "keypoints", s.keypoints[:, :17]),
    "empty": lambda s: setattr(s, "keypoints", s.keypoints[:0]),
    "confidence must have shape": lambda s: setattr(s, "confidence", s.confidence[:, :5]),
    "within": lambda s: setattr(s, "confidence", s.confidence * 2),
    "fps must be positive, got 0": lambda s: setattr(s, "fps", 0.0),
    "fps must be positive, got -30": lambda s: setattr(s, "fps", -30.0),
    "size": lambda s: setattr(s, "size", (0, 10)),
}


@pytest.mark.parametrize("problem", list(BROKEN))
def test_validation_names_the_problem(problem):
    seq = moving_sequence(T=10)
    BROKEN[problem](seq)
    with pytest.raises(InputError, match=problem) as err:
        seq.validate("poses.npz")
    assert str(err.value).startswith("poses.npz: ")


def test_nan_keypoints_counted():
    seq = moving_sequence(T=10)
    seq.keypoints[3, 4, 0] = np.nan
    seq.keypoints[7, 1, 1] = np.inf
    with pytest.raises(InputError, match=r"poses.npz: keypoints contain NaN or infinite values in 2 frame"):
        seq.validate("poses.npz")


def test_load_rejects_bad_files(tmp_path):
    (tmp_path / "text.npz").write_text("hello")
    np.savez(tmp_path / "nokp.npz", other=np.zeros(3))
    np.savez(tmp_path / "joints.npz", keypoints=np.zeros((4, 17, 2), np.float32))
    np.savez(tmp_path / "nan.npz", keypoints=np.full((4, 21, 2), np.nan, np.float32))
    np.savez(tmp_path / "fps.npz", keypoints=np.zeros((4, 21, 2), np.float32), fps=np.float64(-1))
    np.savez(tmp_path / "names.npz", keypoints=np.zeros((4, 21, 2), np.float32), joints=np.asarray(["a"] * 21))
    for name, problem in [
        ("text.npz", "not a readable"),
        ("nokp.npz", "keypoints"),
        ("joints.npz", "17 joints"),
        ("nan.npz", "NaN"),
        ("fps.npz", "fps"),
        ("names.npz", "joint names"),
        ("absent.npz", "not found"),
    ]:
        with pytest.raises(InputError, match=problem) as err:
            PoseSequence.load(tmp_path / name)
        assert str(err.value).startswith(str(tmp_path / name))
