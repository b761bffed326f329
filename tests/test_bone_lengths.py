"""The shipped generator's dancer keeps a human skeleton: each bone about as long as the real
dancers' it learned from, in body heights, and the same length from the first frame of a song
to the last.

The reference lengths are written down, measured once from the training data (the real
dancers' clips of ../shared/data: CMU modern, AIST++, G1 and the ballroom mocap, projected to
the front view as the training set is): per clip, a bone's 95th-percentile length in the image
(its full length, seen when it is not foreshortened) over 3.3 x the median neck-to-mid-hip
length; then the median over the 79 clips. They do not come from the generator.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from generator.contract.skeleton import J

# bone -> its length in body heights in the real training clips (see the module docstring)
REAL_BONES = {
    ("neck", "mid_hip"): 0.311,
    ("neck", "r_shoulder"): 0.101,
    ("neck", "l_shoulder"): 0.101,
    ("r_shoulder", "r_elbow"): 0.153,
    ("l_shoulder", "l_elbow"): 0.156,
    ("r_elbow", "r_wrist"): 0.151,
    ("l_elbow", "l_wrist"): 0.155,
    ("r_hip", "r_knee"): 0.287,
    ("l_hip", "l_knee"): 0.286,
    ("r_knee", "r_ankle"): 0.244,
    ("l_knee", "l_ankle"): 0.229,
}
# The 10th-90th percentile of the clips' own lengths spans about +-25 % of these (bodies and
# the data sets' joint conventions differ), so a dance whose median bone is 25 % off is no one's.
MEDIAN_TOLERANCE = 0.25
SEED_TOLERANCE = 0.40  # one seed draws one dancer's proportions: wider, but not a 1.3x arm on top
# Every bone keeps its length through a song (pixels, first frame to last), hands and ears too.
SHINS = [("r_knee", "r_ankle"), ("l_knee", "l_ankle")]
RIGID_BONES = [b for b in REAL_BONES if b not in SHINS] + [
    ("r_wrist", "r_hand"),
    ("l_wrist", "l_hand"),
    ("nose", "r_ear"),
    ("nose", "l_ear"),
    ("r_ankle", "r_big_toe"),
    ("l_ankle", "l_big_toe"),
    ("neck", "nose"),
]
MAX_DRIFT = 0.03
# forearm over upper arm (the legs are left out: the generator keeps the 2D lengths of its first
# drawn pose, whose thigh is often foreshortened by a bent hip; docs/limitations.md)
LIMB_PAIRS = [(("r_shoulder", "r_elbow"), ("r_elbow", "r_wrist")), (("l_shoulder", "l_elbow"), ("l_elbow", "l_wrist"))]
PROPORTION_TOLERANCE = 0.25
SEEDS = range(6)
STYLES = ("hiphop", "waltz")


def _lengths(kp: np.ndarray, bones) -> np.ndarray:
    """(T, len(bones)) pixel lengths, measured here with numpy (not the generator's own code)."""
    a = np.array([J[p] for p, _ in bones])
    b = np.array([J[c] for _, c in bones])
    return np.hypot(*(kp[:, b] - kp[:, a]).transpose(2, 0, 1))


@pytest.fixture(scope="module")
def dances(tmp_path_factory):
    from conftest import write_drum_song
    from generator.music import SAMPLE_RATE, load_music, music_features
    from generator.sampling import DanceGenerator

    song = write_drum_song(tmp_path_factory.mktemp("song") / "drums.wav", 20.0, SAMPLE_RATE, swell=True)
    features = music_features(load_music(song))
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        gen = DanceGenerator.from_pretrained()
        return {
            (style, seed): gen.generate(features, style=style, seed=seed).keypoints
            for style in STYLES
            for seed in SEEDS
        }
    finally:
        torch.set_num_threads(before)


def _in_body_heights(kp: np.ndarray) -> np.ndarray:
    """Median length of each REAL_BONES bone over the song, in body heights (3.3 torsos)."""
    lengths = _lengths(kp, list(REAL_BONES))
    torso = np.median(_lengths(kp, [("neck", "mid_hip")]))
    return np.median(lengths, 0) / (3.3 * torso)


def test_every_bone_is_as_long_as_the_real_dancers(dances):
    reference = np.array(list(REAL_BONES.values()))
    per_dance = np.stack([_in_body_heights(kp) for kp in dances.values()])
    ratio = np.median(per_dance, 0) / reference
    off = {f"{a}-{b}": f"{r:.2f}x" for (a, b), r in zip(REAL_BONES, ratio) if abs(r - 1) > MEDIAN_TOLERANCE}
    assert not off, f"bones unlike the real dancers' (median over {len(dances)} dances): {off}"
    worst = per_dance / reference
    bad = {
        f"{key}: {a}-{b}": f"{worst[i, k]:.2f}x"
        for i, key in enumerate(dances)
        for k, (a, b) in enumerate(REAL_BONES)
        if abs(worst[i, k] - 1) > SEED_TOLERANCE
    }
    assert not bad, f"a dance whose bones are no human's: {bad}"
    # and each limb's proportions: the far bone over the near one, against the real dancers'
    for near, far in LIMB_PAIRS:
        i, k = list(REAL_BONES).index(near), list(REAL_BONES).index(far)
        real = reference[k] / reference[i]
        for key, row in zip(dances, per_dance):
            got = row[k] / row[i]
            assert abs(got / real - 1) <= PROPORTION_TOLERANCE, (
                f"{key}: {'-'.join(far)} is {got:.2f}x {'-'.join(near)} (real dancers {real:.2f}x)"
            )


def test_bones_keep_their_length_over_the_whole_song(dances, bones=RIGID_BONES):
    for key, kp in dances.items():
        lengths = _lengths(kp, bones)
        drift = (lengths.max(0) - lengths.min(0)) / np.median(lengths, 0)
        worst = int(np.argmax(drift))
        assert drift[worst] <= MAX_DRIFT, (
            f"{key}: {'-'.join(bones[worst])} changes by {100 * drift[worst]:.1f} % over the song"
        )
        # and no slow creep either: the last seconds' lengths are the first seconds'
        first, last = np.median(lengths[:60], 0), np.median(lengths[-60:], 0)
        assert np.allclose(first, last, rtol=0.01), f"{key}: bones creep over the song"


def test_shins_keep_their_length_when_a_foot_is_held(dances):
    test_bones_keep_their_length_over_the_whole_song(dances, SHINS)


def test_the_checks_see_a_stretched_or_drifting_arm(dances):
    """A check that cannot fail is not one: 30 % longer forearms, or forearms that grow over the
    song, planted in a copy of one dance, fail."""
    kp = next(iter(dances.values())).copy()
    long_arms = kp.copy()
    for side in "rl":
        e, w = J[f"{side}_elbow"], J[f"{side}_wrist"]
        long_arms[:, w] = kp[:, e] + 1.3 * (kp[:, w] - kp[:, e])
    with pytest.raises(AssertionError):
        test_every_bone_is_as_long_as_the_real_dancers({("long", s): long_arms for s in range(3)})
    grow = np.linspace(0, 0.1, len(kp))[:, None]
    drifting = kp.copy()
    drifting[:, J["l_wrist"]] += (kp[:, J["l_wrist"]] - kp[:, J["l_elbow"]]) * grow
    with pytest.raises(AssertionError):
        test_bones_keep_their_length_over_the_whole_song({("drift", 0): drifting})
