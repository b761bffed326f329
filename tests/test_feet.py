"""The generator's foot step (generator.feet) and its training term (generator.model.feet_l1):
a dance that floats rests on a foot, a standing foot slides no faster than its style's real
dancers let it, no bone stretches, and the training term sees floating and skating."""

from __future__ import annotations

import numpy as np
import torch

from generator.contract.skeleton import J
from tests.tiny import SMALL_GENERATOR
from generator.feet import FEET, contact_labels, ground_feet, lock_feet, plant_feet
from generator.model import feet_l1

FPS = 30.0


def contact_slide(kp: np.ndarray, fps: float) -> float:
    """Median sideways speed of weight-bearing feet, as the real-motion judge measures it."""
    from train.evaluation.metrics import contact_sideways_speeds

    return float(np.median(contact_sideways_speeds(kp, None, fps)))


def stander(T: int = 240) -> np.ndarray:
    """(T, 21, 2) body heights, y down, floor at y = 0.5: a body standing with straight legs,
    feet apart on the floor, arms swinging."""
    kp = np.zeros((T, 21, 2))
    pose = {
        "nose": (0, -0.45),
        "neck": (0, -0.31),
        "mid_hip": (0, 0),
        "r_shoulder": (-0.1, -0.31),
        "l_shoulder": (0.1, -0.31),
        "r_elbow": (-0.15, -0.17),
        "l_elbow": (0.15, -0.17),
        "r_wrist": (-0.17, -0.03),
        "l_wrist": (0.17, -0.03),
        "r_hip": (-0.05, 0),
        "l_hip": (0.05, 0),
        "r_knee": (-0.07, 0.25),
        "l_knee": (0.07, 0.25),
        "r_ankle": (-0.08, 0.48),
        "l_ankle": (0.08, 0.48),
        "r_big_toe": (-0.1, 0.5),
        "l_big_toe": (0.1, 0.5),
    }
    for name, xy in pose.items():
        kp[:, J[name]] = xy
    t = np.arange(T) / FPS
    kp[:, J["r_wrist"], 1] += 0.05 * np.sin(2 * np.pi * t)
    return kp


def _leg_lengths(kp):
    return np.stack(
        [np.linalg.norm(kp[:, k] - kp[:, h], axis=-1) for h, k, _, _ in FEET]
        + [np.linalg.norm(kp[:, a] - kp[:, k], axis=-1) for _, k, a, _ in FEET],
        1,
    )


def _tiny_generator_file(path, extra: dict) -> np.ndarray:
    """A small untrained generator of the styles waltz and hiphop, written to ``path`` with the
    metadata ``extra``; returns its style means."""
    from generator.model import DanceModel, GeneratorConfig
    from generator.music import FeatureStats
    from generator.sampling import save_generator

    cfg = GeneratorConfig(**dict(SMALL_GENERATOR, window=40))
    stats = FeatureStats(np.zeros(36, np.float32), np.ones(36, np.float32))
    means = np.random.default_rng(0).normal(size=(2, 32)).astype(np.float32)
    save_generator(path, DanceModel(cfg).eval(), stats, ["waltz", "hiphop"], means, extra=extra)
    return means


def test_a_dance_that_bobs_as_a_whole_is_put_back_on_its_feet():
    kp = stander()
    t = np.arange(len(kp)) / FPS
    lift = 0.06 * (0.5 - 0.5 * np.cos(2 * np.pi * 2 * t))  # both feet leave the floor twice a second
    floating = kp.copy()
    floating[..., 1] -= lift[:, None]
    assert contact_labels(floating, FPS).mean() < 0.6
    grounded = ground_feet(floating, FPS)
    lowest = np.max([np.maximum(grounded[:, a, 1], grounded[:, t_, 1]) for _, _, a, t_ in FEET], 0)
    assert np.abs(lowest - 0.5).max() < 0.01  # the lower foot on the floor line
    np.testing.assert_allclose(_leg_lengths(grounded), _leg_lengths(floating), atol=1e-9)  # a translation
    assert contact_labels(grounded, FPS).mean() > 0.9


def test_a_jump_keeps_what_exceeds_the_float_allowance():
    kp = stander()
    jump = np.zeros(len(kp))
    jump[100:115] = 0.3 * np.sin(np.linspace(0, np.pi, 15))  # a real jump, 0.3 body heights
    kp[..., 1] -= jump[:, None]
    grounded = ground_feet(kp, FPS, max_lift=0.12)
    hip_y = grounded[:, J["mid_hip"], 1]
    assert hip_y[100:115].min() < -0.15  # still in the air


def _sliding_stander(speed: float, T: int = 240) -> np.ndarray:
    """Both feet on the floor, sliding sideways at ``speed`` body heights/s (the body stays)."""
    kp = stander(T)
    dx = speed * np.arange(T) / FPS
    for side in "rl":
        for j in ("ankle", "big_toe"):
            kp[:, J[f"{side}_{j}"], 0] += dx
        kp[:, J[f"{side}_knee"], 0] += dx / 2  # the knee follows half-way so the leg stays a leg
    return kp


def test_a_standing_foot_slides_no_faster_than_allowed_and_no_bone_stretches():
    kp = _sliding_stander(0.3)
    contacts = contact_labels(kp, FPS)
    assert contacts[:, 0].mean() > 0.9
    held = lock_feet(kp, contacts, axes=(0,), max_speed=0.05 / FPS)
    inner = slice(10, 200)
    speed = np.abs(np.diff(held[inner, J["r_ankle"], 0])) * FPS
    assert speed.max() <= 0.05 + 1e-6
    assert contact_slide(held, FPS) < 0.06 < 0.25 < contact_slide(kp, FPS)
    # vertical motion is not held: the foot's y is its own (but for a leg drawn in to its reach)
    np.testing.assert_allclose(held[:, J["r_ankle"], 1], kp[:, J["r_ankle"], 1], atol=2e-3)
    before, after = _leg_lengths(kp), _leg_lengths(held)
    assert np.abs(after - before).max() < 2e-3 * before.max()


def test_a_held_foot_the_leg_cannot_reach_is_drawn_in_not_stretched():
    kp = _sliding_stander(0.6)  # far more than a leg can reach
    held = lock_feet(kp, contact_labels(kp, FPS), axes=(0,), max_speed=0.0)
    shin = np.linalg.norm(held[:, J["r_ankle"]] - held[:, J["r_knee"]], axis=-1)
    thigh = np.linalg.norm(held[:, J["r_knee"]] - held[:, J["r_hip"]], axis=-1)
    shin0 = np.linalg.norm(kp[:, J["r_ankle"]] - kp[:, J["r_knee"]], axis=-1)
    thigh0 = np.linalg.norm(kp[:, J["r_knee"]] - kp[:, J["r_hip"]], axis=-1)
    np.testing.assert_allclose(shin, shin0, rtol=1e-6)
    np.testing.assert_allclose(thigh, thigh0, rtol=1e-6)


def test_an_ankle_moved_almost_onto_the_hip_does_not_stretch_the_thigh():
    from generator.feet import move_ankle

    kp = stander(10)
    kp[:, J["r_knee"], 0] -= 0.05  # thigh and shin of different lengths
    lengths = _leg_lengths(kp)
    hip = kp[:, J["r_hip"]]
    move_ankle(kp, 0, np.arange(10), hip + np.array([0.01, 0.005]))  # closer than |thigh - shin|
    np.testing.assert_allclose(_leg_lengths(kp), lengths, rtol=1e-6)


def test_plant_feet_lets_a_glide_glide_and_plants_a_street_foot():
    kp = _sliding_stander(0.12)
    glide = plant_feet(kp, FPS, slide=0.14)  # a waltz's real feet slide ~0.14
    plant = plant_feet(kp, FPS, slide=0.02)  # a street dancer's ~0.02
    assert contact_slide(glide, FPS) > 0.09
    assert contact_slide(plant, FPS) < 0.03


def test_feet_term_sees_floating_and_skating():
    kp = stander(120)
    target = torch.from_numpy(kp.reshape(1, 120, 42)).float()
    vel_mask = torch.ones(1, 119, 21)
    assert float(feet_l1(target, target, vel_mask, FPS)) < 1e-6
    t = torch.arange(120) / FPS
    float_up = target.clone().view(1, 120, 21, 2)
    float_up[..., 1] -= (0.05 * (0.5 - 0.5 * torch.cos(2 * np.pi * 2 * t)))[None, :, None]
    skate = torch.from_numpy(_sliding_stander(0.3, 120).reshape(1, 120, 42)).float()
    floating = float(feet_l1(float_up.reshape(1, 120, 42), target, vel_mask, FPS))
    skating = float(feet_l1(skate, target, vel_mask, FPS))
    assert floating > 0.01 and skating > 0.05
    # and its gradient leads back to the floor
    x = float_up.reshape(1, 120, 42).clone().requires_grad_(True)
    opt = torch.optim.Adam([x], lr=0.003)
    for _ in range(60):
        opt.zero_grad()
        feet_l1(x, target, vel_mask, FPS).backward()
        opt.step()
    assert float(feet_l1(x, target, vel_mask, FPS).detach()) < 0.5 * floating


def test_named_styles_get_their_own_slide_and_a_file_without_a_table_a_default():
    from generator.feet import DEFAULT_FOOT_SLIDE
    from generator.sampling import DanceGenerator

    gen = DanceGenerator.from_pretrained()
    table = gen.foot_slide
    if table is None:
        assert gen.foot_slide_for(gen.style_means[0]) == DEFAULT_FOOT_SLIDE
        table = np.linspace(0.01, 0.2, len(gen.style_names))
        gen.foot_slide = table
    for i, _ in enumerate(gen.style_names):
        assert abs(gen.foot_slide_for(gen.style_means[i]) - table[i]) < 1e-3
    mix = 0.5 * (gen.style_means[0] + gen.style_means[1])
    assert min(table[0], table[1]) - 1e-9 <= gen.foot_slide_for(mix) <= max(table[0], table[1]) + 1e-9


def test_the_slide_table_travels_from_the_data_set_to_the_weights_file(tmp_path):
    import json

    import pytest

    from generator.contract.errors import InputError
    from generator.sampling import DanceGenerator
    from train.data.datasets import synthetic_foot_slide

    (tmp_path / "index.json").write_text(
        json.dumps({"kind": "dance2video-synth", "items": [], "foot_slide": {"waltz": 0.14, "hiphop": 0.02}})
    )
    assert synthetic_foot_slide(tmp_path) == {"waltz": 0.14, "hiphop": 0.02}
    (tmp_path / "index.json").write_text(
        json.dumps({"kind": "dance2video-synth", "items": [], "foot_slide": {"waltz": "fast"}})
    )
    with pytest.raises(InputError, match="foot_slide"):
        synthetic_foot_slide(tmp_path)
    path = tmp_path / "g.safetensors"
    means = _tiny_generator_file(path, {"foot_slide": [0.14, 0.02]})
    gen = DanceGenerator.from_pretrained(path)
    assert gen.foot_slide_for(means[0]) == pytest.approx(0.14, abs=1e-3)
    assert gen.foot_slide_for(means[1]) == pytest.approx(0.02, abs=1e-3)
    _tiny_generator_file(path, {"foot_slide": [0.14]})
    with pytest.raises(InputError, match="foot_slide"):
        DanceGenerator.from_pretrained(path)


# --- the foot step: stand, then step -----------------------------------------------------


def _travelling_skater(speed: float = 0.25, T: int = 300) -> np.ndarray:
    """The regressed dance's fault: the whole body travels sideways at ``speed`` body heights/s
    and both feet glide along with it, never leaving the floor."""
    kp = stander(T)
    kp[..., 0] += (speed * np.arange(T) / FPS)[:, None]
    return kp


def _lifted(kp: np.ndarray, f: int) -> np.ndarray:
    """Frames where foot ``f`` is clearly off the floor (its ankle 0.03 body heights up)."""
    _, _, a, _ = FEET[f]
    return kp[:, a, 1] < np.median(kp[:, a, 1]) - 0.03


def test_a_gliding_foot_stands_then_steps_and_keeps_up_with_the_body():
    from generator.feet import FootStep, step_feet

    kp = _travelling_skater()
    step = FootStep(stance_slide=0.005, lag=0.05)
    out = step_feet(kp, FPS, step)
    before, after = contact_slide(kp, FPS), contact_slide(out, FPS)
    assert before > 0.2 and after < 0.3 * before  # standing feet no longer glide
    for f, (_, _, a, _) in enumerate(FEET):
        lifted = _lifted(out, f)
        starts = np.flatnonzero(np.diff(lifted.astype(int)) == 1)
        assert len(starts) >= 6  # it steps, ~10 s of travel
        trail = np.abs(out[:, a, 0] - kp[:, a, 0])
        assert trail.max() < step.lag + 0.25 * step.step_s + 0.02  # never left behind
    # one foot in the air at a time: a walk, not a hop
    assert not (_lifted(out, 0) & _lifted(out, 1)).any()
    np.testing.assert_allclose(_leg_lengths(out), _leg_lengths(kp), rtol=1e-6)


def test_a_shorter_lag_steps_more_often_and_moves_the_ankles_faster():
    from generator.feet import FootStep, step_feet
    from train.evaluation.metrics import real_motion_stats

    kp = _travelling_skater()
    short, long_ = (step_feet(kp, FPS, FootStep(stance_slide=0.005, lag=lag)) for lag in (0.03, 0.09))
    steps = lambda out: sum(int((np.diff(_lifted(out, f).astype(int)) == 1).sum()) for f in range(2))  # noqa: E731
    assert steps(short) > 1.2 * steps(long_)
    assert real_motion_stats(short)["ankles"] > real_motion_stats(long_)["ankles"]


def test_the_lag_is_fit_to_the_ankle_speed_asked_for():
    from generator.feet import FootStep, step_feet
    from train.evaluation.calibrate import CalibrationConfig, fit_lag, median_stat

    dances = [_travelling_skater(0.25), _travelling_skater(0.3)]
    cfg = CalibrationConfig(iterations=10)
    lo = median_stat([step_feet(d, FPS, FootStep(0.005, 0.2)) for d in dances], "ankles")
    hi = median_stat([step_feet(d, FPS, FootStep(0.005, 0.02)) for d in dances], "ankles")
    target = 0.5 * (lo + hi)
    lag, got = fit_lag(dances, FootStep(0.005), target, cfg)
    assert abs(got - target) < 0.15 * target
    assert 0.02 < lag < 0.2
    faster, _ = fit_lag(dances, FootStep(0.005), 0.9 * hi, cfg)
    assert faster < lag  # faster feet: shorter lag


def _hoverer(T: int = 300) -> np.ndarray:
    """The regression's other fault: the left foot hovers 0.06 body heights up all the time
    (the knee bent for it), and kicks to 0.22 for a third of a second in the middle."""
    from generator.feet import move_ankle

    kp = stander(T)
    kp[:, J["l_knee"], 0] = 0.14  # a bent knee leaves the leg room to lift
    up = np.full(T, 0.06)
    up[T // 2 : T // 2 + 10] = 0.22
    a = J["l_ankle"]
    move_ankle(kp, 1, np.arange(T), kp[:, a] - np.stack([np.zeros(T), up], 1))
    return kp


def test_a_hovering_foot_is_set_down_and_a_kick_stays_a_kick():
    from generator.feet import FootStep, foot_heights, step_feet

    kp = _hoverer()
    out = step_feet(kp, FPS, FootStep(0.005, 0.05, hover_power=3.0))
    before, after = foot_heights(kp, FPS)[0][:, 1], foot_heights(out, FPS)[0][:, 1]
    mid = len(kp) // 2 + 5
    assert np.median(before) > 0.05 and np.median(after) < 0.01  # the hover is on the floor
    assert after[mid] > 0.6 * before[mid]  # the kick keeps most of its height
    np.testing.assert_allclose(_leg_lengths(out), _leg_lengths(kp), rtol=1e-6)
    plain = step_feet(kp, FPS, FootStep(0.005, 0.05))  # power 1: heights as the model's
    assert np.median(foot_heights(plain, FPS)[0][:, 1]) > 0.05


def test_the_hover_power_is_fit_to_how_high_real_feet_go():
    from generator.feet import FootStep
    from train.evaluation.calibrate import CalibrationConfig, fit_hover

    dances = [_hoverer(), _hoverer(240)]
    step = FootStep(0.005, 0.05)
    settled, got = fit_hover(dances, step, 0.03, CalibrationConfig(iterations=10))
    assert settled.hover_power > 1.2 and abs(got - 0.03) < 0.01
    kept, _ = fit_hover(dances, step, 0.5, CalibrationConfig(iterations=10))  # feet already lower: no change
    assert kept.hover_power == 1.0


def test_a_file_with_a_foot_step_table_steps_and_a_bad_table_is_refused(tmp_path):
    import pytest
    from generator.contract.errors import InputError
    from generator.sampling import DanceGenerator

    path = tmp_path / "g.safetensors"
    table = {"stance_slide": [0.01, 0.001], "lag": [0.04, 0.03]}
    means = _tiny_generator_file(path, {"foot_step": table})
    gen = DanceGenerator.from_pretrained(path)
    assert gen.foot_step_for(means[0]).lag == pytest.approx(0.04, abs=1e-3)
    assert gen.foot_step_for(means[1]).stance_slide == pytest.approx(0.001, abs=1e-4)
    for bad in ({"lag": [0.04]}, {"stride": [1, 2]}, {"lag": ["far", 0.03]}):
        _tiny_generator_file(path, {"foot_step": bad})
        with pytest.raises(InputError, match="foot_step"):
            DanceGenerator.from_pretrained(path)


def test_calibrate_writes_a_file_whose_feet_step(tmp_path, capsys):
    """`dance2video-train calibrate` on the shipped generator, one training song: the file it
    writes carries a foot step for every style and an amplitude fit to the set's dances, and
    bad input exits 2 with one line."""
    import json
    import os
    from pathlib import Path

    import pytest

    from generator.amplitude import Amplitude, home_angles, widen
    from generator.music import load_music, music_features
    from generator.sampling import DanceGenerator
    from train.cli import main

    shared = Path(
        os.environ.get("DANCE2VIDEO_SHARED_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data")
    )
    if not (shared / "real_motion").is_dir() or not (shared / "music").is_dir():
        if os.environ.get("CI"):
            pytest.fail(f"shared data not found under {shared}")
        pytest.skip(f"shared data not found under {shared}")
    root = tmp_path / "set"
    (root / "features").mkdir(parents=True)
    (root / "dances").mkdir()
    features = music_features(load_music(shared / "music" / "supertux_chipdisko.ogg"))[:300]
    np.savez_compressed(root / "features" / "song.npz", features=features)
    # the set's hiphop dance: the shipped generator's own, its slow swing half as wide again
    shipped = DanceGenerator.from_pretrained(None)
    shipped.amplitude = None  # the network's own swing
    dance = shipped.generate(features, style="hiphop", seed=0)
    home = home_angles([dance.keypoints])
    dance.keypoints[:] = widen(dance.keypoints, Amplitude(slow=[1.5] * 3, home=home), dance.fps)
    dance.save(root / "dances" / "x.npz")
    item = {
        "song": "song",
        "style": "hiphop",
        "split": "train",
        "features": "features/song.npz",
        "dance": "dances/x.npz",
    }
    (root / "index.json").write_text(
        json.dumps({"kind": "dance2video-synth", "version": 1, "fps": 30, "items": [item]})
    )
    out = tmp_path / "calibrated.safetensors"
    assert (
        main(
            [
                "calibrate",
                "--weights",
                "default",
                "--data",
                str(root),
                "--motion-root",
                str(shared),
                "-o",
                str(out),
                "--songs",
                "1",
            ]
        )
        == 0
    )
    gen = DanceGenerator.from_pretrained(out)
    assert gen.foot_step is not None and all(len(v) == len(gen.styles) for v in gen.foot_step.values())
    assert 0.015 <= gen.foot_step_for(gen.style_embedding("hiphop")).lag <= 0.25
    # the amplitude undoes the set's wider swing for the style it has a dance of, and only there
    wide = gen.amplitude_for(gen.style_embedding("hiphop"))
    assert np.all(wide.slow >= 1.2) and np.all(wide.slow <= 1.9), wide.slow
    assert gen.amplitude_for(gen.style_embedding("waltz")).identity
    capsys.readouterr()
    (root / "index.json").write_text(
        json.dumps({"kind": "dance2video-synth", "version": 1, "fps": 30, "items": [{**item, "split": "val"}]})
    )
    assert (
        main(
            [
                "calibrate",
                "--weights",
                "default",
                "--data",
                str(root),
                "--motion-root",
                str(shared),
                "-o",
                str(tmp_path / "never.safetensors"),
            ]
        )
        == 2
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no training song" in err[0] and not (tmp_path / "never.safetensors").exists()
