"""Each metric against a case whose answer is known in closed form."""

import numpy as np
import pytest

from train.evaluation import distances, metrics
from generator.contract.constants import BEAT, N_FEATURES, RMS
from generator.contract.poses import PoseSequence
from generator.contract.skeleton import J, N_JOINTS

FPS = 30
BEAT_FRAMES = 16  # 112.5 BPM; even, so half a beat is a whole frame
BEAT_S = BEAT_FRAMES / FPS


def standing_pose(height=200.0, x0=128.0, y0=230.0):
    """A plausible upright figure in pixels (feet at y0)."""
    rel = {  # (x, y) as fractions of height, y up from the feet
        "nose": (0, 0.93),
        "neck": (0, 0.82),
        "r_shoulder": (-0.11, 0.8),
        "r_elbow": (-0.15, 0.64),
        "r_wrist": (-0.16, 0.5),
        "l_shoulder": (0.11, 0.8),
        "l_elbow": (0.15, 0.64),
        "l_wrist": (0.16, 0.5),
        "mid_hip": (0, 0.53),
        "r_hip": (-0.06, 0.53),
        "r_knee": (-0.07, 0.28),
        "r_ankle": (-0.07, 0.04),
        "l_hip": (0.06, 0.53),
        "l_knee": (0.07, 0.28),
        "l_ankle": (0.07, 0.04),
        "r_ear": (-0.03, 0.95),
        "l_ear": (0.03, 0.95),
        "r_hand": (-0.16, 0.45),
        "l_hand": (0.16, 0.45),
        "r_big_toe": (-0.09, 0),
        "l_big_toe": (0.09, 0),
    }
    p = np.zeros((N_JOINTS, 2), np.float32)
    for name, (x, y) in rel.items():
        p[J[name]] = (x0 + x * height, y0 - y * height)
    return p


def swaying_dance(n_frames, shift_s=0.0, amplitude=40.0):
    """Whole body sways left-right; speed ~ |sin|, zero (a sharp stop) every beat + shift."""
    t = (np.arange(n_frames) + 0.5) / FPS
    t0 = 0.5 / FPS + shift_s
    x = amplitude * np.cos(np.pi * (t - t0) / BEAT_S)
    kp = standing_pose()[None].repeat(n_frames, 0)
    kp[..., 0] += x[:, None]
    return PoseSequence(kp, np.ones(kp.shape[:2], np.float32), fps=FPS)


def beat_times(n_frames):
    """Music beats at frame middles, every BEAT_FRAMES, after the first beat."""
    return (np.arange(BEAT_FRAMES, n_frames - 2, BEAT_FRAMES) + 0.5) / FPS


def test_dance_on_the_beat_scores_one():
    n = 10 * FPS
    dance = metrics.dance_beats(swaying_dance(n))
    music = beat_times(n)
    assert metrics.beat_align_score(music, dance, sigma=0.1, over="music") == pytest.approx(1.0, abs=1e-9)
    ba, bm = metrics.beat_hit_rate(music, dance, tolerance=0.1)
    assert ba == bm == len(music)
    # and every detected dance beat is one of the sways' stops
    assert metrics.beat_align_score(music, dance, over="dance") == pytest.approx(1.0, abs=1e-9)


@pytest.mark.parametrize("sigma", [0.1, 0.25, 0.5])
def test_half_beat_shift_gives_analytic_score(sigma):
    n = 10 * FPS
    dance = metrics.dance_beats(swaying_dance(n, shift_s=BEAT_S / 2))
    music = beat_times(n)
    expected = np.exp(-((BEAT_S / 2) ** 2) / (2 * sigma**2))
    assert metrics.beat_align_score(music, dance, sigma=sigma) == pytest.approx(expected, rel=1e-6)
    assert metrics.beat_hit_rate(music, dance, tolerance=0.1) == (0, len(music))


def test_pixels_and_normalized_units_agree_and_stillness_has_no_beats():
    seq = swaying_dance(6 * FPS)
    normed, _, _ = seq.normalized()
    np.testing.assert_allclose(metrics.dance_beats(seq), metrics.dance_beats(normed))
    still = PoseSequence(standing_pose()[None].repeat(90, 0), None, fps=FPS)
    assert len(metrics.dance_beats(still)) == 0
    assert metrics.beat_align_score([1.0], [], over="music") == 0.0


def test_beat_matching_is_one_to_one():
    # two dance beats near one music beat count once
    assert metrics.match_beats([1.0, 2.0], [0.98, 1.02, 3.0], tolerance=0.05) == 1
    assert metrics.beat_hit_rate([1.0, 2.0], [1.0, 2.04], tolerance=0.05) == (2, 2)


def test_music_beats_read_the_flags():
    f = np.zeros((90, N_FEATURES), np.float32)
    f[[10, 40, 70], BEAT] = 1
    np.testing.assert_allclose(metrics.music_beats(f), (np.array([10, 40, 70]) + 0.5) / FPS)


def test_dance_that_follows_the_loudness_correlates_one():
    n = 20 * FPS
    t = np.arange(n) / FPS
    rms = 0.05 + 0.04 * np.sin(2 * np.pi * t / 7.0) ** 2 + 0.02 * (t > 12)
    f = np.zeros((n, N_FEATURES), np.float32)
    f[:, RMS] = rms
    kp = standing_pose()[None].repeat(n, 0)
    kp[..., 0] += np.cumsum(rms * 60)[:, None]  # travels right at a speed proportional to RMS
    corr = metrics.intensity_correlation(f, kp, window=1.0)
    assert corr > 0.99
    # a dance at constant speed carries no intensity information
    kp2 = standing_pose()[None].repeat(n, 0)
    kp2[..., 0] += np.arange(n)[:, None] * 0.5
    assert np.isnan(metrics.intensity_correlation(f, kp2)) or abs(metrics.intensity_correlation(f, kp2)) < 0.2


def test_frechet_identical_and_shifted_gaussians():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(20000, 4))
    assert distances.frechet_distance(a, a) == pytest.approx(0.0, abs=1e-6)
    shift = np.array([1.0, -2.0, 0.5, 0.0])
    b = rng.normal(size=(20000, 4)) + shift
    assert distances.frechet_distance(a, b) == pytest.approx((shift**2).sum(), rel=0.03)
    # closed form with different diagonal covariances: sum (sqrt s1 - sqrt s2)^2
    s1, s2 = np.array([1.0, 4.0]), np.array([9.0, 1.0])
    got = distances.frechet_from_stats([0, 0], np.diag(s1), [3, 0], np.diag(s2))
    assert got == pytest.approx(9 + ((np.sqrt(s1) - np.sqrt(s2)) ** 2).sum(), rel=1e-9)


def test_diversity_is_the_spread():
    rng = np.random.default_rng(1)
    same = [np.ones((10, 3)) * k for k in range(4)]  # initial pose ignored
    assert distances.diversity_fid(same) == pytest.approx(0.0, abs=1e-9)
    spread = [rng.normal(scale=2.0, size=(4000, 3))]
    assert distances.diversity_fid(spread) == pytest.approx(3 * 4.0, rel=0.05)


def test_kinetic_features_of_circular_motion():
    # every joint on a circle of radius r at angular speed w: |v| = w r, |a| = w^2 r
    n, r, w = 600, 0.1, 2 * np.pi * 1.5
    t = np.arange(n) / FPS
    base, _, _ = PoseSequence(standing_pose()[None], None).normalized()
    kp = base.repeat(n, 0).astype(np.float64)
    kp[..., 0] += (r * np.cos(w * t))[:, None]
    kp[..., 1] += (r * np.sin(w * t))[:, None]
    k = metrics.kinetic_features_2d(kp[:, :, :], fps=FPS).reshape(N_JOINTS, 3)
    # input is already in body heights, so the normalization keeps the units
    # (central differences see sin(w dt)/(w dt) of the true speed, and its square for |a|)
    f = np.sin(w / FPS) / (w / FPS)
    np.testing.assert_allclose(k[:, 0], 0.5 * (w * r * f) ** 2 / 2, rtol=0.01)
    np.testing.assert_allclose(k[:, 1], 0.5 * (w * r * f) ** 2 / 2, rtol=0.01)
    np.testing.assert_allclose(k[:, 2], w**2 * r * f**2, rtol=0.01)


def test_fid_k_and_div_k():
    rng = np.random.default_rng(2)
    real = rng.normal(size=(3000, 6)) * 3 + 5
    assert distances.fid_k(real, real) == pytest.approx(0.0, abs=1e-6)
    gen = real + 3 * np.array([1, 0, 0, 0, 0, 0])  # one std shift after standardising
    assert distances.fid_k(real, gen) == pytest.approx(1.0, rel=0.02)
    pts = np.array([[0, 0], [3, 4]], float)
    assert distances.mean_pairwise_distance(pts) == pytest.approx(5.0)


def test_style_accuracy():
    assert distances.style_accuracy(["a", "b", "c", "a"], ["a", "b", "a", "a"]) == 0.75
    with pytest.raises(ValueError):
        distances.style_accuracy([], [])
