"""The measures against real dancers (train.evaluation.metrics, 'motion against real dancers') and the
judge's rules (train.evaluation.motion_judge), on small synthetic stick figures made here."""

import importlib.machinery
import importlib.util
from pathlib import Path

import numpy as np
import pytest

from generator.contract.skeleton import J, N_JOINTS
from train.evaluation.metrics import body_height, body_speed, contact_labels, gaussian_smooth, real_motion_stats
from train.evaluation.motion_judge import (
    BALLROOM_BAND,
    REAL_STREET,
    REAL_STREET_MEAN,
    ballroom_reference,
    dance_stats,
    judge,
    judge_style,
    reference_for,
    street_reference,
)

FPS = 30.0
H = 200.0  # body height of the stick figure, pixels: ear top at y=100, feet at y=300
GROUND = 300.0
MOTION_CHECK = Path(__file__).resolve().parents[2] / "shared" / "hooks" / "motion-check"


def stick(T: int, hip_x=None, hip_y=None) -> np.ndarray:
    """(T, 21, 2) pixel poses of a standing stick figure, head top (ears) at y = 100 and the
    lowest foot points (ankles, big toes) at y = 300 when the hip is at (128, 200)."""
    base = {
        "nose": (128, 105),
        "r_ear": (120, 100),
        "l_ear": (136, 100),
        "neck": (128, 130),
        "r_shoulder": (108, 135),
        "r_elbow": (104, 165),
        "r_wrist": (102, 192),
        "r_hand": (101, 200),
        "l_shoulder": (148, 135),
        "l_elbow": (152, 165),
        "l_wrist": (154, 192),
        "l_hand": (155, 200),
        "mid_hip": (128, 200),
        "r_hip": (116, 200),
        "r_knee": (116, 250),
        "r_ankle": (116, 300),
        "l_hip": (140, 200),
        "l_knee": (140, 250),
        "l_ankle": (140, 300),
        "r_big_toe": (106, 300),
        "l_big_toe": (150, 300),
    }
    kp = np.zeros((T, N_JOINTS, 2))
    for name, xy in base.items():
        kp[:, J[name]] = xy
    if hip_x is not None:
        kp[..., 0] += np.asarray(hip_x, float)[:, None] - 128
    if hip_y is not None:
        kp[..., 1] += np.asarray(hip_y, float)[:, None] - 200
    return kp


def _rotate_chain(kp, names, angle):
    """Rotate joints ``names[1:]`` about ``names[0]`` by ``angle`` (T,) radians: rigid bones."""
    pivot = kp[:, J[names[0]]].copy()
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    for n in names[1:]:
        d = kp[:, J[n]] - pivot
        kp[:, J[n]] = pivot + np.concatenate([c * d[:, :1] - s * d[:, 1:], s * d[:, :1] + c * d[:, 1:]], 1)


def dancer(T: int = 300, amplitude: float = 1.0, period_s: float = 1.0) -> np.ndarray:
    """A rigid stick figure that dances: the hip sways sideways and the arms swing, all as
    1 - cos (speed zero every half period, on frames), scaled by ``amplitude``."""
    t = np.arange(T) / FPS
    phase = (1 - np.cos(2 * np.pi * t / period_s)) / 2  # 0..1, still at every half period
    kp = stick(T, hip_x=128 + amplitude * 40 * phase)
    _rotate_chain(kp, ["r_shoulder", "r_elbow", "r_wrist", "r_hand"], amplitude * 1.2 * phase)
    _rotate_chain(kp, ["l_shoulder", "l_elbow", "l_wrist", "l_hand"], -amplitude * 1.2 * phase)
    _rotate_chain(kp, ["l_hip", "l_knee", "l_ankle", "l_big_toe"], -amplitude * 0.5 * phase)
    return kp


def beat_features(T: int, every: int = 15) -> np.ndarray:
    """(T, 36) music features whose beat flags fall on every ``every``-th frame from 0."""
    f = np.zeros((T, 36), np.float32)
    f[::every, 35] = 1.0
    return f


# --- speeds, heights, spread --------------------------------------------------------------


def test_body_height_of_a_known_stick_figure():
    kp = stick(10)
    assert body_height(kp) == pytest.approx(H)
    # a missing toe does not count; the median over frames ignores a one-frame crouch
    kp[3, :, 1] = (kp[3, :, 1] - 200) * 0.5 + 200
    cf = np.ones(kp.shape[:2])
    cf[:, J["r_big_toe"]] = 0
    kp[:, J["r_big_toe"], 1] = 999
    assert body_height(kp, cf) == pytest.approx(H)


def test_a_still_pose_has_no_speed():
    s = real_motion_stats(stick(90))
    for k in ("hip", "wrists", "ankles", "spread", "skating"):
        assert abs(s[k]) < 1e-9, k
    assert s["contact_fraction"] == 1.0
    assert s["bone_cv_median"] < 1e-12
    assert np.abs(body_speed(stick(90))).max() < 1e-9


def test_a_pose_translated_at_half_a_body_height_per_second():
    T = 150
    x = 128 + 0.5 * H * np.arange(T) / FPS
    s = real_motion_stats(stick(T, hip_x=x))
    for k in ("hip", "wrists", "ankles"):
        assert s[k] == pytest.approx(0.5, abs=1e-3), k
    assert s["spread"] < 1e-9
    assert np.median(body_speed(stick(T, hip_x=x))) == pytest.approx(0.5, abs=1e-3)
    # both feet on the ground sliding as fast as they move: skating ~1
    assert s["skating"] == pytest.approx(1.0, abs=0.02)
    assert contact_labels(stick(T, hip_x=x)).all()


def test_speeds_do_not_depend_on_the_pixel_scale():
    kp = dancer(240)
    a = real_motion_stats(kp)
    b = real_motion_stats(kp * 3.7 + np.array([40.0, -25.0]))
    for k, v in a.items():
        assert b[k] == pytest.approx(v, rel=1e-6, abs=1e-9), k


def _gain(freq_hz: float) -> float:
    """The sigma-2-frames Gaussian's gain at ``freq_hz`` (its discrete kernel, radius 6)."""
    n = np.arange(-6, 7)
    k = np.exp(-0.5 * (n / 2.0) ** 2)
    k /= k.sum()
    return float(np.sum(k * np.cos(2 * np.pi * freq_hz / FPS * n)))


def test_spread_of_limbs_oscillating_at_a_known_amplitude():
    T, f, A = 300, 0.5, 0.1  # 10 s, whole periods; amplitude 0.1 body heights
    kp = stick(T)
    for name in ("r_wrist", "l_wrist", "r_ankle", "l_ankle"):
        kp[:, J[name], 0] += A * H * np.sin(2 * np.pi * f * np.arange(T) / FPS)
    s = real_motion_stats(kp)
    # std of a sine is A/sqrt(2); 4 of the 21 joints x 2 coordinates move, in x only
    expected = 4 * A / np.sqrt(2) * _gain(f) / (2 * N_JOINTS)
    assert s["spread"] == pytest.approx(expected, rel=0.01)
    # the wrists' speed: |A w cos| has median A w cos(pi/4) (smoothed by the same gain)
    assert s["wrists"] == pytest.approx(A * 2 * np.pi * f * np.cos(np.pi / 4) * _gain(f), rel=0.02)


def test_gaussian_smooth_matches_a_plain_kernel():
    x = np.random.default_rng(0).normal(size=(50, 3))
    r = 6
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / 2.0) ** 2)
    k /= k.sum()
    pad = np.concatenate([np.repeat(x[:1], r, 0), x, np.repeat(x[-1:], r, 0)])
    ref = np.stack([np.convolve(pad[:, c], k, mode="valid") for c in range(3)], 1)
    assert np.allclose(gaussian_smooth(x), ref, atol=1e-12)


# --- feet ------------------------------------------------------------------------------------


def test_a_foot_sliding_on_the_ground_skates():
    T = 120
    kp = stick(T)
    slide = 0.3 * H * np.arange(T) / FPS  # the right foot slides sideways on the floor
    for n in ("r_ankle", "r_big_toe"):
        kp[:, J[n], 0] += slide
    s = real_motion_stats(kp)
    assert contact_labels(kp)[:, 0].all()
    # the sideways speed of weight-bearing feet over the ankles' speed, both pooled over the feet
    assert s["skating"] == pytest.approx(1.0, abs=0.05)


def test_a_planted_foot_does_not_skate_while_the_other_steps():
    T = 240
    t = np.arange(T) / FPS
    kp = stick(T)
    # the right foot steps every second: 0.6 s in the air (up 0.2 body heights, 0.3 across), 0.4 s down
    cyc, into = np.divmod(t, 1.0)
    air = into < 0.6
    s_air = np.clip(into / 0.6, 0, 1)
    lift = np.where(air, np.sin(np.pi * s_air), 0.0) * 0.2 * H
    across = np.where(cyc % 2 == 0, s_air, 1 - s_air) * 0.3 * H
    for n in ("r_ankle", "r_big_toe"):
        kp[:, J[n], 0] += across
        kp[:, J[n], 1] -= lift
    kp[:, J["r_knee"]] = (kp[:, J["r_hip"]] + kp[:, J["r_ankle"]]) / 2
    labels = contact_labels(kp)
    assert labels[:, 1].all()  # the planted left foot, every frame
    smooth_lift = gaussian_smooth(lift)
    assert not labels[smooth_lift > 0.1 * H, 0].any()  # the stepping foot up in the air
    s = real_motion_stats(kp)
    assert s["skating"] < 0.05
    assert s["ankles"] >= 0


# --- motion-check -----------------------------------------------------------------------------


def _motion_check():
    if not MOTION_CHECK.is_file():
        pytest.skip("no ../shared/hooks/motion-check")
    loader = importlib.machinery.SourceFileLoader("motion_check", str(MOTION_CHECK))
    spec = importlib.util.spec_from_loader("motion_check", loader)
    mod = importlib.util.module_from_spec(spec)
    loader.exec_module(mod)
    return mod


def test_the_same_figures_as_motion_check(tmp_path):
    mc = _motion_check()
    rng = np.random.default_rng(3)
    T = 200
    kp = stick(T) + np.cumsum(rng.normal(0, 1.5, (T, N_JOINTS, 2)), 0)
    kp += np.cumsum(rng.normal(0, 2.0, (T, 1, 2)), 0)  # the whole body wanders too
    np.savez(tmp_path / "d.npz", keypoints=kp.astype(np.float32), fps=np.float32(FPS))
    theirs = mc.motion(str(tmp_path / "d.npz"))
    ours = real_motion_stats(kp.astype(np.float32))
    for k in ("hip", "wrists", "ankles", "spread"):
        assert ours[k] == pytest.approx(theirs[k], rel=1e-5), k
    assert mc.REAL == REAL_STREET and mc.REAL_MEAN == REAL_STREET_MEAN


# --- the judge -------------------------------------------------------------------------------


def test_the_dancer_is_on_the_beat_and_its_shift_is_not():
    kp = dancer(300)
    s = dance_stats(kp, beat_features(300))
    assert s["bas"] > 0.9 and s["ctl"] < 0.3


def test_a_real_dance_passes_and_the_same_damped_to_30_percent_fails():
    T = 300
    real = {"source": "ballroom", "style": "rumba", "held_out": True, **dance_stats(dancer(T), beat_features(T))}
    damped = dance_stats(dancer(T, amplitude=0.3), beat_features(T))
    ref = reference_for("rumba", [real])
    assert ref.kind == "ballroom"
    ok = judge(real, ref)
    assert ok.passed, ok.summary()
    bad = judge(damped, ref)
    assert not bad.passed
    assert {"hip", "wrists", "spread"} <= set(bad.failed)
    assert BALLROOM_BAND[0] > 0.3
    # the per-style verdict: the median of the items and how many pass one by one
    res = judge_style("rumba", [real, damped], ref)
    assert res["n"] == 2 and res["items_passed"] == 1


def test_a_ballroom_dance_off_the_beat_fails():
    T = 300
    real = {"source": "ballroom", "style": "waltz", **dance_stats(dancer(T), beat_features(T))}
    off = dance_stats(np.roll(dancer(T), 7, axis=0), beat_features(T))
    v = judge(off, ballroom_reference("waltz", [real]))
    assert v.failed == ["beat"], v.summary()


def test_street_rules_on_the_real_figures():
    ref = street_reference([{"skating": 0.5}])
    real = {
        **REAL_STREET_MEAN,
        "skating": 0.4,
        "bone_cv_median": 0.0,
        "bone_cv_worst": 0.0,
        "bas": float("nan"),
        "ctl": float("nan"),
    }
    assert judge(real, ref).passed
    damped = {**real, **{k: 0.3 * v for k, v in REAL_STREET_MEAN.items()}}
    assert set(judge(damped, ref).failed) == {"hip", "wrists", "ankles", "spread"}
    # above half the mean but outside the real range also fails; so do skating and bones
    fast = {**real, "hip": 0.9}
    assert judge(fast, ref).failed == ["hip"]
    assert judge({**real, "skating": 0.9}, ref).failed == ["skating"]
    assert judge({**real, "bone_cv_worst": 0.2}, ref).failed == ["bone_cv"]


def test_references_by_kind():
    rows = [
        {"source": "aistpp", "style": "hiphop", "skating": 0.2},
        {"source": "g1", "style": "jazz", "skating": 0.6},
        {"source": "cmu", "style": "modern", "skating": 0.1},
        {
            "source": "ballroom",
            "style": "waltz",
            "held_out": True,
            "skating": 0.7,
            "hip": 0.1,
            "wrists": 0.2,
            "ankles": 0.1,
            "spread": 0.08,
        },
    ]
    assert reference_for("popping", rows).skating == pytest.approx(0.4)  # every street clip
    assert reference_for("modern", rows).skating == pytest.approx(0.1)  # the same style
    w = reference_for("waltz", rows)
    assert w.kind == "ballroom" and w.mean["hip"] == pytest.approx(0.1) and w.skating == pytest.approx(0.7)


def test_the_benchmark_skips_without_real_data(tmp_path, capsys):
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "real_motion.py"
    spec = importlib.util.spec_from_file_location("real_motion_benchmark", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--data", str(tmp_path / "nothing")]) == 0
    assert "skipped" in capsys.readouterr().out
