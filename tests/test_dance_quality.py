"""The shipped generator dances: the whole body moves as much as the choreographies it
learned from, limbs keep their length, the style and the music each change the dance.

Each check is a function that raises AssertionError with the measured figures, so the
planted-fault tests below can show that a frozen dance, an arms-only dance, an ignored
style or ignored music is caught (a check that cannot fail is not a check).
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from train.metrics import beat_align_score, dance_beats, music_beats, whole_body_motion
from generator.music import music_features
from generator.sampling import DanceGenerator
from train.synthetic.choreography import choreograph
from train.synthetic.music import make_song

SECONDS = 12.0
STYLES = ("popping", "locking", "anime")


@pytest.fixture(scope="module")
def gen():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield DanceGenerator.from_pretrained()
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def songs():
    """Two procedural songs at different tempi (features only)."""
    return [music_features(make_song(seed, SECONDS, tempo=tempo).music()) for seed, tempo in ((901, 96.0), (902, 132.0))]


def judge_songs(n: int) -> list[np.ndarray]:
    return [music_features(make_song(910 + k, SECONDS, tempo=100.0 + 8 * k).music()) for k in range(n)]


def rule_clips(features: list[np.ndarray]) -> list:
    """Two rule dances a style of each song, listed as the corpus lists them."""
    from train.datasets import DanceClip
    return [DanceClip(f, choreograph(f, style, seed=s), style, f"song{k}")
            for k, f in enumerate(features) for style in STYLES for s in range(2)]


def judged(model, kp) -> str:
    """The style most of a dance's 4 s windows get."""
    from train.motion_report import motion_statistics
    votes = list(model.predict(motion_statistics(kp)))
    return max(STYLES, key=votes.count)


@pytest.fixture(scope="module")
def judge():
    """The real-song report's judge (logistic regression on motion statistics of 4 s windows),
    trained on rule dances of three other procedural songs: kp -> style."""
    from train.motion_report import motion_classifier
    model = motion_classifier(rule_clips(judge_songs(3)))
    return lambda kp: judged(model, kp)


def _normed(kp):
    from train.metrics import normalized_keypoints
    return normalized_keypoints(kp)


# --- the checks ------------------------------------------------------------------------

def check_whole_body(kp: np.ndarray, rule: list[np.ndarray]) -> None:
    """The dance moves its whole body about as much as the rule choreographies of the same
    music: hips and feet too, not only the arms; and it does not freeze."""
    g = whole_body_motion(kp)
    r = {k: np.mean([whole_body_motion(x)[k] for x in rule]) for k in g}
    ratios = {k: g[k] / max(r[k], 1e-9) for k in ("joint_speed", "hip_speed", "ankle_speed", "hip_range_x")}
    low = {k: v for k, v in ratios.items() if v < 0.4}
    assert not low, f"too little whole-body motion against the choreographies: {ratios}"
    still = np.mean(np.linalg.norm(np.diff(_normed(kp), axis=0), axis=-1).max(-1) < 1e-4)
    assert still < 0.5, f"frozen in {still:.0%} of frames"


def check_rigid(kp: np.ndarray) -> None:
    from train.metrics import bone_length_cv
    cv = bone_length_cv(kp)
    assert np.nanmedian(cv) <= 0.02 and np.nanmax(cv) <= 0.08, f"limbs stretch: bone CV median " \
        f"{np.nanmedian(cv):.3f}, worst {np.nanmax(cv):.3f}"


def check_on_beat(features: np.ndarray, kp: np.ndarray, other_features: np.ndarray) -> None:
    """The stops land on this song's beats, clearly more than on another song's beats."""
    own = beat_align_score(music_beats(features), dance_beats(kp), 0.1, "music")
    other = beat_align_score(music_beats(other_features), dance_beats(kp), 0.1, "music")
    assert own >= other + 0.15, f"not on this song's beat: BAS {own:.2f} vs {other:.2f} on another song's beats"


def _apart(a: np.ndarray, b: np.ndarray) -> float:
    """Mean joint distance (body heights) of two dances, up to the side that leads: an odd seed
    dances the mirror image, which is a choice of side, not of style."""
    from generator.sampling import mirror_normalized
    x, y = _normed(a), _normed(b)
    centre = np.array([y[..., 0].mean(), 0.0])        # mirrored about the dance's own centre column
    y_mirrored = mirror_normalized(y - centre) + centre
    return min(float(np.abs(x - y).mean()), float(np.abs(x - y_mirrored).mean()))


def check_style_matters(judge, dances: dict[tuple[str, int], np.ndarray]) -> None:
    """Same music: another style is another style to an independent judge (trained on rule
    dances of other songs), and two seeds of one style are the same style to it. Raw pose
    distance cannot say this: two rule dancers of one style differ by more than two styles do."""
    wrong = {f"{style} seed {seed}": got for (style, seed), kp in dances.items() if (got := judge(kp)) != style}
    assert not wrong, f"style ignored: the judge named {wrong}"


def check_seeds_differ(a: np.ndarray, b: np.ndarray, rule_pair: tuple[np.ndarray, np.ndarray]) -> None:
    """Same music and style, two seeds that lead with the same side: two dances, at least 0.4x
    as far apart as two rule dancers of the song (up to the side that leads). A floor under
    today's shipped file on this 12 s song (0.45x in anime, 1.01x in locking, 0.92x in popping),
    not issue 15's goal: it catches seeds that dance one dance."""
    within, rule = _apart(a, b), _apart(*rule_pair)
    assert within >= 0.4 * rule, f"seeds ignored: seeds 0 / 2 {within:.3f} apart, two rule dancers {rule:.3f} body heights"


def check_music_matters(a: np.ndarray, b: np.ndarray) -> None:
    """Same style and seed, another song: another dance (speed curves differ)."""
    from train.metrics import motion_speed
    n = min(len(a), len(b))
    sa, sb = motion_speed(a[:n]), motion_speed(b[:n])
    corr = float(np.corrcoef(sa, sb)[0, 1])
    assert corr < 0.8, f"music ignored: the two songs' dances move alike (speed correlation {corr:.2f})"


# --- on the shipped weights ------------------------------------------------------------

@pytest.mark.parametrize("style", STYLES)
def test_whole_body_moves_rigidly_on_the_beat(gen, songs, style):
    feats, other = songs
    kp = gen.generate(feats, style=style, seed=0).keypoints
    rule = [choreograph(feats, style, seed=s).keypoints for s in range(2)]
    check_whole_body(kp, rule)
    check_rigid(kp)
    check_on_beat(feats, kp, other)


def test_style_seed_and_music_change_the_dance(gen, songs, judge):
    feats, other = songs
    dances = {(s, seed): gen.generate(feats, style=s, seed=seed).keypoints for s in STYLES for seed in (0, 2)}
    check_style_matters(judge, dances)
    for s in STYLES:
        rule = (choreograph(feats, s, seed=0).keypoints, choreograph(feats, s, seed=1).keypoints)
        check_seeds_differ(dances[s, 0], dances[s, 2], rule)
        check_music_matters(dances[s, 0], gen.generate(other, style=s, seed=0).keypoints)


# --- planted faults: each check catches its fault --------------------------------------

def test_frozen_or_arms_only_dance_is_caught(songs):
    feats = songs[0]
    rule = [choreograph(feats, "locking", seed=s).keypoints for s in range(2)]
    frozen = np.repeat(rule[0][:1], len(rule[0]), axis=0)
    with pytest.raises(AssertionError, match="whole-body|frozen"):
        check_whole_body(frozen, rule)
    arms_only = np.repeat(rule[0][:1], len(rule[0]), axis=0)
    arms = [3, 4, 6, 7, 17, 18]                   # elbows, wrists, hands
    arms_only[:, arms] = rule[0][:, arms]
    with pytest.raises(AssertionError, match="whole-body"):
        check_whole_body(arms_only, rule)


def test_stretching_limbs_and_off_beat_are_caught(songs):
    feats, other = songs
    kp = choreograph(feats, "anime", seed=0).keypoints.copy()
    stretched = kp.copy()
    stretched[:, 4] += (stretched[:, 4] - stretched[:, 3]) * 0.3 * np.sin(np.arange(len(kp)) / 5)[:, None]
    with pytest.raises(AssertionError, match="stretch"):
        check_rigid(stretched)
    check_on_beat(feats, kp, other)               # the rule dance itself passes ...
    with pytest.raises(AssertionError, match="beat"):
        check_on_beat(other, kp, feats)           # ... and is off another song's beat


def test_ignored_style_seed_and_music_are_caught(gen, songs, judge, monkeypatch):
    feats, other = songs
    # A zeroed style input: every style name gives the dance of the zero embedding.
    zero = np.zeros_like(gen.style_embedding("popping"))
    monkeypatch.setattr(gen, "_resolve", lambda style: (zero, "zeroed"))
    same = {(s, 0): gen.generate(feats, style=s, seed=0).keypoints for s in STYLES}
    with pytest.raises(AssertionError, match="style ignored"):
        check_style_matters(judge, same)
    # Ignored seed: seeds 0 and 2 dance one dance.
    rule = (choreograph(feats, "locking", seed=0).keypoints, choreograph(feats, "locking", seed=1).keypoints)
    with pytest.raises(AssertionError, match="seeds ignored"):
        check_seeds_differ(same["popping", 0], same["popping", 0], rule)
    # Ignored music: the same dance whatever the song.
    with pytest.raises(AssertionError, match="music ignored"):
        check_music_matters(same["popping", 0], same["popping", 0])


def test_the_style_judge_learns_every_style_from_a_set_listed_song_by_song():
    """The real-song report's independent judge: trained on rule dances listed as the corpus
    lists them (per song: popping x2, locking x2, anime x2), it must see and name every style
    on a song it never saw. Planted fault: the plain stride the first version used saw no anime."""
    from train.motion_report import balanced_sample, motion_classifier
    songs = judge_songs(4)
    clips = rule_clips(songs[:3])
    held_out = songs[3]
    picked = balanced_sample(clips, 6)
    assert sorted(c.style for c in picked) == ["anime"] * 2 + ["locking"] * 2 + ["popping"] * 2
    model = motion_classifier(picked)
    assert [judged(model, choreograph(held_out, s, seed=5).keypoints) for s in STYLES] == list(STYLES)
    strided = clips[:: len(clips) // 6]          # the old sampling: every third clip
    assert "anime" not in {c.style for c in strided}
    assert "anime" not in [judged(motion_classifier(strided), choreograph(held_out, s, seed=5).keypoints)
                           for s in STYLES]
