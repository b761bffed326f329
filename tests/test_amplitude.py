"""The dance's swing about its home pose (generator.amplitude): what widening keeps, what it
changes, and how a generator file carries it."""

from __future__ import annotations

import numpy as np
import pytest

from generator.amplitude import MAX_GAIN, PART_JOINTS, Amplitude, bone_angles, home_angles, mix, widen
from generator.contract.constants import FPS
from generator.contract.skeleton import J
from tests.test_feet import _tiny_generator_file, stander


def dancer(T: int = 300) -> np.ndarray:
    """The stander with a slow sway of the trunk (0.5 Hz), a slow swing of the left forearm
    (0.4 Hz) and quick arm and leg motion (3 Hz)."""
    kp = stander(T)
    t = np.arange(T) / FPS
    hip = kp[:, J["mid_hip"]].copy()
    sway = 0.15 * np.sin(2 * np.pi * 0.5 * t)  # radians about the hip
    c, s = np.cos(sway)[:, None], np.sin(sway)[:, None]
    for name in ("neck", "nose", "r_shoulder", "l_shoulder", "r_elbow", "l_elbow", "r_wrist", "l_wrist"):
        d = kp[:, J[name]] - hip
        kp[:, J[name]] = hip + np.concatenate([c * d[:, :1] - s * d[:, 1:], s * d[:, :1] + c * d[:, 1:]], 1)
    kp[:, J["r_wrist"], 0] += 0.03 * np.sin(2 * np.pi * 3 * t)
    kp[:, J["l_wrist"], 0] += 0.06 * np.sin(2 * np.pi * 0.4 * t)
    kp[:, J["r_big_toe"], 1] -= 0.01 * (1 + np.sin(2 * np.pi * 3 * t))
    return kp


def bones(kp):
    from generator.kinematics import KINEMATIC_TREE

    return np.stack([np.linalg.norm(kp[:, b] - kp[:, a], axis=-1) for a, b in KINEMATIC_TREE], 1)


def spread(kp, joints):
    c = kp - kp[:, J["mid_hip"] : J["mid_hip"] + 1]
    return c[:, list(joints)].std(0).mean()


def speed(kp, joints):
    return np.linalg.norm(np.diff(kp[:, list(joints)], axis=0), axis=-1).mean() * FPS


def test_gains_of_one_change_nothing_and_widening_keeps_bones_and_hips():
    kp = dancer()
    home = home_angles([kp])
    np.testing.assert_array_equal(widen(kp, Amplitude(home=home), FPS), kp)
    wide = widen(kp, Amplitude(slow=[1.8, 1.5, 1.2], fast=[0.6, 1.4, 1.0], home=home), FPS)
    np.testing.assert_allclose(bones(wide), bones(kp), atol=1e-9)
    np.testing.assert_allclose(wide[:, J["mid_hip"]], kp[:, J["mid_hip"]], atol=1e-12)
    assert np.abs(wide - kp).max() > 0.01
    # with an onset the dance starts from its own first pose and is wide a second later
    onset = widen(kp, Amplitude(slow=[1.8, 1.5, 1.2], fast=[0.6, 1.4, 1.0], home=home), FPS, onset_frames=30)
    np.testing.assert_allclose(onset[0], kp[0], atol=1e-9)
    np.testing.assert_allclose(onset[60:], wide[60:], atol=1e-9)


def test_legs_swung_wider_reach_along_the_floor_not_into_the_air():
    T = 300
    kp = stander(T)
    kp[:, J["r_knee"]], kp[:, J["l_knee"]] = (-0.13, 0.24), (0.13, 0.24)  # knees bent out: room to reach
    t = np.arange(T) / FPS
    hip = kp[:, J["r_hip"]].copy()
    swing = 0.2 * np.sin(2 * np.pi * 0.3 * t)[:, None]  # the right leg swung out and in about its hip
    c, s = np.cos(swing), np.sin(swing)
    for name in ("r_knee", "r_ankle", "r_big_toe"):
        d = kp[:, J[name]] - hip
        kp[:, J[name]] = hip + np.concatenate([c * d[:, :1] - s * d[:, 1:], s * d[:, :1] + c * d[:, 1:]], 1)
    wide = widen(kp, Amplitude(slow=[1, 1, 2.5], home=home_angles([kp])), FPS)
    foot = lambda p: np.maximum(p[:, J["r_ankle"], 1], p[:, J["r_big_toe"], 1])  # noqa: E731
    other = lambda p: np.maximum(p[:, J["l_ankle"], 1], p[:, J["l_big_toe"], 1])  # noqa: E731
    out_x = lambda p: np.ptp(p[:, J["r_ankle"], 0])  # noqa: E731
    assert out_x(wide) > 1.5 * out_x(kp)  # the foot reaches wider along the floor ...
    gap = lambda p: np.maximum(other(p), foot(p)) - foot(p)  # noqa: E731
    assert (gap(wide) - gap(kp)).max() < 1e-6  # ... and never higher above the lower foot than it was
    np.testing.assert_allclose(bones(wide), bones(kp), atol=1e-9)  # the knee bends for it


def test_the_slow_gain_widens_the_sway_and_the_quick_gain_sets_the_quick_motion():
    kp = dancer()
    home = home_angles([kp])
    trunk = PART_JOINTS["trunk"]
    slow = widen(kp, Amplitude(slow=[1.6, 1, 1], home=home), FPS)
    assert spread(slow, trunk) > 1.4 * spread(kp, trunk)
    # the 3 Hz wrist motion: a quick gain below one calms it, above one quickens it, the sway stays
    arms = (J["r_wrist"],)
    calm = widen(kp, Amplitude(fast=[1, 0.5, 1], home=home), FPS)
    quick = widen(kp, Amplitude(fast=[1, 1.5, 1], home=home), FPS)
    assert speed(calm, arms) < 0.8 * speed(kp, arms) < 0.8 * speed(quick, arms)
    assert spread(calm, trunk) == pytest.approx(spread(kp, trunk), rel=1e-6)


def test_a_swing_through_the_far_side_turns_without_a_jump_and_never_past_a_half_turn():
    T = 200
    kp = stander(T)
    # the right arm raised from hanging to overhead and back, through the side
    a = np.pi * 0.5 * (1 - np.cos(2 * np.pi * np.arange(T) / T))  # 0 -> pi -> 0 about hanging
    shoulder = kp[:, J["r_shoulder"]]
    for name, r in (("r_elbow", 0.14), ("r_wrist", 0.28)):
        kp[:, J[name]] = shoulder + r * np.stack([-np.sin(a), np.cos(a)], 1)
    home = home_angles([stander(10)])
    wide = widen(kp, Amplitude(slow=[2, 2, 2], fast=[2, 2, 2], home=home), FPS)
    step = np.linalg.norm(np.diff(wide[:, J["r_wrist"]], axis=0), axis=-1)
    assert step.max() < 3 * np.linalg.norm(np.diff(kp[:, J["r_wrist"]], axis=0), axis=-1).max()
    dev = np.angle(np.exp(1j * (bone_angles(wide) - home)))
    assert np.abs(dev).max() <= np.pi
    # overhead stays overhead: the wrist above the shoulder where the arm was raised
    top = int(np.argmax(a))
    assert wide[top, J["r_wrist"], 1] < shoulder[top, 1] - 0.2


def test_a_style_mix_mixes_gains_and_home_poses():
    table = {"slow": [[1.0] * 3, [2.0] * 3], "fast": [[1.0] * 3, [0.5] * 3], "home": [[0.1] * 20, [0.3] * 20]}
    half = mix(table, np.array([0.5, 0.5]))
    np.testing.assert_allclose(half.slow, 1.5)
    np.testing.assert_allclose(half.fast, 0.75)
    np.testing.assert_allclose(half.home, 0.2, atol=1e-9)
    with pytest.raises(ValueError, match="outside"):
        Amplitude(slow=[MAX_GAIN + 1.0, 1, 1])
    # style weights a rounding error over one: a gain at the bound stays at it
    edge = mix({"slow": [[MAX_GAIN] * 3], "fast": [[1.0] * 3], "home": [[0.1] * 20]}, np.array([1.0 + 1e-7]))
    np.testing.assert_allclose(edge.slow, MAX_GAIN)


def test_a_file_with_an_amplitude_widens_its_dance_and_a_bad_table_is_refused(tmp_path):
    from generator.contract.errors import InputError
    from generator.sampling import DanceGenerator

    path = tmp_path / "g.safetensors"
    home = [0.0] * 20
    table = {"slow": [[2.0] * 3, [1.0] * 3], "fast": [[1.0] * 3, [1.0] * 3], "home": [home, home]}
    means = _tiny_generator_file(path, {"amplitude": table})
    gen = DanceGenerator.from_pretrained(path)
    feats = np.random.default_rng(0).normal(size=(90, 36)).astype(np.float32)
    wide = gen.generate(feats, style="waltz", seed=0).keypoints
    assert gen.amplitude_for(means[1]).identity
    gen.amplitude = None
    assert np.abs(gen.generate(feats, style="waltz", seed=0).keypoints - wide).max() > 1e-3
    for bad in (
        {"slow": table["slow"], "home": table["home"]},  # no quick gains
        {**table, "slow": [[2.0] * 3]},  # one style of two
        {**table, "fast": [[9.0] * 3, [1.0] * 3]},  # out of range
        {**table, "home": [[0.0] * 19, home]},  # a bone short
    ):
        _tiny_generator_file(path, {"amplitude": bad})
        with pytest.raises(InputError, match="amplitude"):
            DanceGenerator.from_pretrained(path)


def test_fit_amplitude_recovers_the_swing_the_teacher_has_more_of():
    from train.evaluation.calibrate import CalibrationConfig, fit_amplitude

    kp = dancer(450)
    home = home_angles([kp])
    taught = widen(kp, Amplitude(slow=[1.5, 1.3, 1.0], fast=[1.0, 1.0, 1.0], home=home), FPS)
    amp, report = fit_amplitude([kp], [taught], CalibrationConfig(iterations=10))
    assert amp.slow[0] == pytest.approx(1.5, abs=0.15)
    assert amp.slow[1] == pytest.approx(1.3, abs=0.15)
    assert set(report) == {"trunk", "arms", "legs"}
