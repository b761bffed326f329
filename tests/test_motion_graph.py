"""The real-motion teacher (``train.corpus.motion_graph``), the foot lock (``generator.feet``) and the
real-teacher data set (``train.corpus.real_music.write_real_set``), all on synthetic inputs: a 3D
dancer who bounces and side-steps at its own pace, click tracks, a 2D stick figure walking."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import write_drum_song
from generator.contract.constants import BEAT, FPS, ONSET, SAMPLE_RATE
from generator.contract.errors import InputError
from generator.contract.skeleton import J, N_JOINTS
from generator.feet import _runs, contact_labels, lock_feet
from generator.music import music_features, music_from_array
from train.evaluation.metrics import music_beats, real_motion_stats, whole_body_motion
from train.corpus.motion_graph import MotionGraphConfig, build_pools, dance_to_music
from train.evaluation.motion_report import beat_scores
from train.data.real_motion import HELD_OUT_BALLROOM, RealMotion, project
from test_real_music import fake_deb  # noqa: F401  (the fixture: a .deb of two drum songs)

THIGH, SHIN = 0.408, 0.374  # metres, a 1.7 m dancer (the contract's standing pose)


# --- synthetic inputs -------------------------------------------------------------------------


def _ease(u):
    return 0.5 - 0.5 * np.cos(np.pi * u)


def _knee(hip, ankle, l1, l2, bend):
    """Knee (N, D) at |hip-knee| = l1, |knee-ankle| = l2, bent toward the unit vector ``bend``."""
    d = ankle - hip
    dist = np.linalg.norm(d, axis=-1, keepdims=True)
    along = (l1**2 - l2**2 + dist**2) / (2 * dist)
    across = np.sqrt(np.maximum(l1**2 - along**2, 0.0))
    u = d / dist
    perp = bend - np.sum(bend * u, -1, keepdims=True) * u
    perp /= np.linalg.norm(perp, axis=-1, keepdims=True)
    return hip + u * along + perp * across


def dancer(
    seconds: float = 20.0,
    moves=(0.6,),
    name: str = "synthetic/hiphop",
    style: str = "hiphop",
    source: str = "cmu",
    **kw,
) -> RealMotion:
    """A 3D dancer (30 fps, metres, y up, facing +z, left at +x) who hits a pose at the end of
    every move (move durations cycle through ``moves`` seconds): down-up bounce of the hips
    (down on the hit), step-touch side steps (one foot lifts and moves, the other stays
    planted; out right, close, out left, close), arms swinging up and down in antiphase.
    Legs by 2-bone IK (rigid thigh and shin, knees forward)."""
    T = int(seconds * FPS)
    t = np.arange(T) / FPS
    hits = np.concatenate([[0.0], np.cumsum(np.resize(moves, int(seconds / min(moves)) + 2))])
    k = np.searchsorted(hits, t, side="right") - 1
    u = (t - hits[k]) / (hits[k + 1] - hits[k])
    s = _ease(u)
    R = np.array([-0.25, -0.25, -0.25, 0.05])  # right ankle x at each hit (period 4)
    L = np.array([0.25, -0.05, 0.25, 0.25])
    rx = R[k % 4] + (R[(k + 1) % 4] - R[k % 4]) * s
    lx = L[k % 4] + (L[(k + 1) % 4] - L[k % 4]) * s
    lift = 0.08 * np.sin(np.pi * u) ** 2
    ry = 0.034 + lift * (R[(k + 1) % 4] != R[k % 4])
    ly = 0.034 + lift * (L[(k + 1) % 4] != L[k % 4])
    zero = np.zeros(T)
    j = np.zeros((T, N_JOINTS, 3))
    hip = np.stack([(rx + lx) / 2, 0.796 - 0.06 * np.cos(np.pi * u) ** 2, zero], -1)
    j[:, J["mid_hip"]] = hip
    j[:, J["r_hip"]], j[:, J["l_hip"]] = hip - [0.102, 0, 0], hip + [0.102, 0, 0]
    j[:, J["r_ankle"]], j[:, J["l_ankle"]] = np.stack([rx, ry, zero], -1), np.stack([lx, ly, zero], -1)
    for side in "rl":
        j[:, J[f"{side}_knee"]] = _knee(
            j[:, J[f"{side}_hip"]], j[:, J[f"{side}_ankle"]], THIGH, SHIN, np.array([0.0, 0.0, 1.0])
        )
        j[:, J[f"{side}_big_toe"]] = j[:, J[f"{side}_ankle"]] + [0, -0.034, 0.15]
    neck = hip + [0, 0.544, 0]
    j[:, J["neck"]], j[:, J["nose"]] = neck, neck + [0, 0.204, 0.1]
    j[:, J["r_ear"]], j[:, J["l_ear"]] = neck + [-0.05, 0.22, 0], neck + [0.05, 0.22, 0]
    raise_ = np.deg2rad([15.0, 80.0])
    for side, sign, phase in (("r", -1, 0), ("l", 1, 1)):
        a0, a1 = raise_[(k + phase) % 2], raise_[(k + phase + 1) % 2]
        th = a0 + (a1 - a0) * s
        sh = neck + [sign * 0.17, 0, 0]
        el = sh + 0.275 * np.stack([sign * np.sin(th), -np.cos(th), zero], -1)
        wr = el + 0.24 * np.stack([sign * np.sin(th + 0.5), -np.cos(th + 0.5), zero], -1)
        j[:, J[f"{side}_shoulder"]], j[:, J[f"{side}_elbow"]], j[:, J[f"{side}_wrist"]] = sh, el, wr
        j[:, J[f"{side}_hand"]] = wr + 0.25 * (wr - el)
    return RealMotion(name, source, style, FPS, j, np.ones((T, N_JOINTS), np.float32), **kw)


def click_track(seconds: float = 15.0, bpm: float = 120.0) -> np.ndarray:
    """Features of a kick drum every beat over a 110 Hz bass line."""
    t = np.arange(int(seconds * SAMPLE_RATE)) / SAMPLE_RATE
    y = 0.2 * np.sin(2 * np.pi * 110 * t)
    for b in np.arange(0, seconds, 60.0 / bpm):
        i = int(b * SAMPLE_RATE)
        n = min(2000, len(y) - i)
        y[i : i + n] += 0.8 * np.sin(2 * np.pi * 60 * t[:n]) * np.exp(-t[:n] * 40)
    return music_features(music_from_array(y.astype(np.float32), SAMPLE_RATE))


def _max_step(kp) -> float:
    """The largest frame-to-frame move of any joint (pixels)."""
    return float(np.linalg.norm(np.diff(np.asarray(kp, np.float64), axis=0), axis=-1).max())


def _picks(pool, dance) -> list[int]:
    """Pool segment indices of a dance's meta 'segments' ('clip@yaw:start')."""
    names = [c.name for c in pool.clips]
    out = []
    for entry in dance.meta["segments"]:
        clip, start = entry.rsplit(":", 1)
        ci = names.index(clip)
        out.append(
            next(s for s in range(len(pool.clip)) if pool.clip[s] == ci and abs(pool.start[s] - float(start)) <= 0.5)
        )
    return out


# --- the teacher on a dancer at its own pace ---------------------------------------------------


@pytest.fixture(scope="module")
def graph():
    hiphop = dancer()  # a hit every 0.6 s
    jazz = dancer(moves=(0.5,), name="synthetic/jazz", style="jazz")
    return hiphop, build_pools([hiphop, jazz]), click_track(15.0, 120.0)


def test_a_dance_to_120_bpm_lands_its_beats_keeps_its_pace_and_has_no_seam_jumps(graph):
    """The dancer hits every 0.6 s, the music every 0.5 s: each move is retimed by 0.83x
    (inside 0.7-1.45), so the hits land on the kicks, speeds rise by about 1.2x and the
    blended seams move no joint much faster than the retimed source does."""
    motion, pools, features = graph
    assert np.diff(music_beats(features)) == pytest.approx(0.5, abs=0.04)
    cfg = MotionGraphConfig()
    dance = dance_to_music(pools, features, "hiphop", seed=0)
    assert dance.keypoints.shape == (len(features), N_JOINTS, 2) and np.isfinite(dance.keypoints).all()
    assert dance.style == "hiphop" and dance.fps == FPS
    assert dance.meta["segments"] and all(s.startswith("synthetic/hiphop@") for s in dance.meta["segments"])

    beats = beat_scores(features, dance.keypoints)
    assert beats["bas_music"] >= beats["ctl_music"] + 0.1, beats  # measured 1.00 vs 0.08

    views = [project(motion, yaw) for yaw in cfg.views]
    src, got = whole_body_motion(views[0].keypoints), whole_body_motion(dance.keypoints)
    lo, hi = 0.9 / cfg.max_stretch, 1.1 / cfg.min_stretch  # ~0.62x .. ~1.57x
    # Mean speeds: the median ankle speed of a step-touch (one foot still half the time) sits on
    # the edge between the still foot's speeds and the moving one's, and jumps with any seam.
    for key in ("hip_speed", "ankle_speed", "joint_speed"):
        assert lo <= got[key] / src[key] <= hi, (key, got[key] / src[key])  # measured 1.13-1.18
    wrists = (
        real_motion_stats(dance.keypoints, dance.confidence)["wrists"]
        / real_motion_stats(views[0].keypoints, views[0].confidence)["wrists"]
    )
    assert lo <= wrists <= hi, wrists

    src_step = max(_max_step(v.keypoints) for v in views)
    body_px = 0.6325 * dance.size[1]
    for seed in (0, 1, 2):
        kp = dance_to_music(pools, features, "hiphop", seed=seed).keypoints
        assert _max_step(kp) <= 1.5 * src_step + 0.01 * body_px, (seed, _max_step(kp), src_step)  # ~1.35x


def test_the_seed_the_style_and_a_track_without_beats(graph):
    _, pools, features = graph
    a, b = (dance_to_music(pools, features, "hiphop", seed=s) for s in (0, 1))
    assert a.meta["segments"] != b.meta["segments"]
    assert np.abs(a.keypoints - b.keypoints).mean() > 1.0  # pixels of a 256 image
    np.testing.assert_array_equal(dance_to_music(pools, features, "hiphop", seed=0).keypoints, a.keypoints)
    jazz = dance_to_music(pools, features, "jazz", seed=0)
    assert jazz.style == "jazz" and all(s.startswith("synthetic/jazz@") for s in jazz.meta["segments"])
    with pytest.raises(ValueError, match="'salsa'.*known: hiphop, jazz"):
        dance_to_music(pools, features, "salsa")

    # A steady tone: the tracker still flags beats on it, so its beat and onset columns are
    # cleared to give a track with no beat at all (the teacher then dances at 120 BPM).
    t = np.arange(12 * SAMPLE_RATE) / SAMPLE_RATE
    flat = music_features(music_from_array((0.3 * np.sin(2 * np.pi * 220 * t)).astype(np.float32), SAMPLE_RATE))
    flat[:, BEAT] = 0.0
    flat[:, ONSET] = 0.0
    assert len(music_beats(flat)) == 0
    still = dance_to_music(pools, flat, "hiphop", seed=0)
    assert still.keypoints.shape == (len(flat), N_JOINTS, 2) and np.isfinite(still.keypoints).all()
    assert still.confidence.min() > 0  # every frame danced
    assert len(still.meta["segments"]) >= 10
    assert still.keypoints[:, J["r_wrist"]].std(0).max() > 5.0  # it moves


# --- time-warp bounds ----------------------------------------------------------------------------


def test_segments_stretch_only_within_the_bounds():
    """Music at 60 BPM (1 s beats). A dancer whose moves alternate 0.3 s and 0.9 s: only the
    0.9 s ones can be retimed onto a beat (~1.2x; the short ones would need ~2.6x or more),
    and only they are danced. A dancer whose every move takes 0.3 s has nothing that fits: the
    dance is not stretched past the bounds but is the full length, finite, standing still."""
    cfg = MotionGraphConfig(calm_share={})  # every segment may be drawn (the street share is tested below)
    features = click_track(12.0, 60.0)
    assert np.diff(music_beats(features)) == pytest.approx(1.0, abs=0.05)

    mixed = build_pools([dancer(moves=(0.3, 0.9), name="synthetic/mixed")], cfg)["hiphop"]
    short = mixed.duration < 0.5  # cut at the speed minima: 0.37-0.4 s and 0.8-0.83 s
    assert short.sum() >= 20 and (mixed.duration[~short] > 0.75).sum() >= 20
    dance = dance_to_music({"hiphop": mixed}, features, "hiphop", seed=3, cfg=cfg)
    assert dance.keypoints.shape == (len(features), N_JOINTS, 2) and np.isfinite(dance.keypoints).all()
    picks = _picks(mixed, dance)
    assert len(picks) >= 8
    durations = mixed.duration[picks]
    assert not short[picks].any(), durations
    stretch = 1.0 / durations  # one beat each
    assert ((stretch >= cfg.min_stretch) & (stretch <= cfg.max_stretch)).all()

    fast = build_pools([dancer(moves=(0.3,), name="synthetic/fast")], cfg)
    assert np.allclose(fast["hiphop"].duration, 0.3, atol=0.04)
    dance = dance_to_music(fast, features, "hiphop", seed=0, cfg=cfg)
    assert dance.keypoints.shape == (len(features), N_JOINTS, 2) and np.isfinite(dance.keypoints).all()
    assert dance.meta["segments"] == []
    assert np.ptp(dance.keypoints, axis=0).max() < 1e-3  # held, not sped up
    assert (dance.confidence > 0).all()


def test_a_street_style_dances_only_its_livelier_segments():
    """calm_share 0.5: no segment from the calmer half of the pool (by energy rank) is drawn;
    with 0 the calm ones are danced too."""
    features = click_track(20.0, 100.0)
    pool = build_pools(
        [dancer(moves=(0.5,), name="synthetic/a"), dancer(moves=(0.8,), name="synthetic/b")],
        MotionGraphConfig(calm_share={}),
    )
    for share in (0.5, 0.0):
        cfg = MotionGraphConfig(calm_share={"hiphop": share})
        dance = dance_to_music(pool, features, "hiphop", seed=1, cfg=cfg)
        ranks = pool["hiphop"].energy_rank[_picks(pool["hiphop"], dance)]
        assert len(ranks) >= 10
        if share:
            assert ranks.min() >= share
        else:
            assert ranks.min() < 0.5


# --- feet ------------------------------------------------------------------------------------------

CYCLE, SWING = 40, 14  # frames of a gait cycle; each foot swings 14 of them
R_SWING, L_SWING = 0, 20  # where in the cycle each foot's swing starts
STRIDE, LIFT, GROUND = 0.25, 0.1, 0.45  # body heights (y down, mid hip at y 0)
LEG = (0.25, 0.24)  # thigh, shin


def walker(T: int = 160, drift: float = 0.0):
    """A 2D stick figure (body heights, y down) walking to +x: each foot stands planted while
    the other swings forward and lifts (double support between). ``drift``: body heights a
    frame that a planted foot slides forward (the knee re-solved, bones kept); it eases back
    during the next swing. Returns (kp (T, 21, 2), stance (T, 2) bool, right then left)."""
    t = np.arange(T)
    hip_x = STRIDE * t / CYCLE
    kp = np.zeros((T, N_JOINTS, 2))
    kp[:, J["mid_hip"], 0] = hip_x
    stance = np.zeros((T, 2), bool)
    for f, (side, start) in enumerate((("r", R_SWING), ("l", L_SWING))):
        c, ph = np.divmod(t - start, CYCLE)
        swing = ph < SWING
        stance[:, f] = ~swing
        # where the foot lands at the end of swing c: 0.325 strides ahead of the hip
        land = lambda c: STRIDE * (c + (start + SWING) / CYCLE + 0.325)  # noqa: E731
        u = np.clip(ph / SWING, 0, 1)
        x = np.where(swing, land(c - 1) + (land(c) - land(c - 1)) * _ease(u), land(c))
        y = GROUND - np.where(swing, LIFT * np.sin(np.pi * u), 0.0)
        slide_end = drift * (CYCLE - SWING)
        d = np.where(swing, slide_end * (1 - _ease(u)), drift * (ph - SWING))
        ankle = np.stack([x + d, y], -1)
        hip = kp[:, J["mid_hip"]] + [0.02 * (1 if side == "l" else -1), 0.0]
        kp[:, J[f"{side}_hip"]], kp[:, J[f"{side}_ankle"]] = hip, ankle
        kp[:, J[f"{side}_knee"]] = _knee(hip, ankle, *LEG, np.array([1.0, 0.0]))
        kp[:, J[f"{side}_big_toe"]] = ankle + [0.05, 0.02]
    upper = {
        "neck": (0.0, -0.3),
        "nose": (0.03, -0.42),
        "r_ear": (-0.01, -0.43),
        "l_ear": (0.01, -0.43),
        "r_shoulder": (-0.02, -0.3),
        "l_shoulder": (0.02, -0.3),
        "r_elbow": (-0.03, -0.15),
        "l_elbow": (0.03, -0.15),
        "r_wrist": (-0.02, 0.0),
        "l_wrist": (0.02, 0.0),
        "r_hand": (-0.02, 0.04),
        "l_hand": (0.02, 0.04),
    }
    for name, off in upper.items():
        kp[:, J[name]] = kp[:, J["mid_hip"]] + off
    return kp, stance


def _interior(mask: np.ndarray, margin: int) -> np.ndarray:
    """Frames at least ``margin`` frames inside a run of True (both ends)."""
    from scipy.ndimage import binary_erosion

    return binary_erosion(mask, np.ones(2 * margin + 1, bool), border_value=1)


def test_contact_labels_of_a_walk_mark_the_planted_foot_only():
    kp, stance = walker()
    contacts = contact_labels(kp, FPS)
    assert contacts.shape == stance.shape and contacts.dtype == bool
    for f in range(2):
        planted, swinging = _interior(stance[:, f], 3), _interior(~stance[:, f], 3)
        assert planted.sum() > 50 and swinging.sum() > 15
        assert contacts[planted, f].all(), f
        assert not contacts[swinging, f].any(), f


def test_lock_feet_holds_a_sliding_planted_foot_and_keeps_the_bones():
    kp, stance = walker(drift=0.002)  # 0.06 body heights a second
    contacts = contact_labels(kp, FPS)
    for f in range(2):  # a horizontal slide changes no label
        assert (contacts[_interior(stance[:, f], 3), f]).all()
        assert not contacts[_interior(~stance[:, f], 3), f].any()
    locked = lock_feet(kp, contacts, ease_frames=3)
    assert locked.shape == kp.shape and np.isfinite(locked).all()
    legs = (("r_hip", "r_knee", "r_ankle", "r_big_toe"), ("l_hip", "l_knee", "l_ankle", "l_big_toe"))
    runs = 0
    for f, (hip, knee, ankle, toe) in enumerate(legs):
        for a, b in _runs(contacts[:, f]):
            if b - a < 10:
                continue
            runs += 1
            held = locked[a + 3 : b - 3, J[ankle]]
            assert np.abs(kp[a + 3 : b - 3, J[ankle], 0] - kp[a, J[ankle], 0]).max() > 0.01  # it did slide
            assert np.abs(held - locked[a, J[ankle]]).max() < 1e-9  # now it stands
            inner = slice(a + 3, b - 3)
            np.testing.assert_allclose(
                locked[inner, J[toe]] - held, kp[inner, J[toe]] - kp[inner, J[ankle]], atol=1e-12
            )  # the toe goes with it
        for a_, b_ in ((hip, knee), (knee, ankle)):
            length = np.linalg.norm(locked[:, J[a_]] - locked[:, J[b_]], axis=-1)
            assert length.std() / length.mean() < 1e-3, (a_, b_)
            np.testing.assert_allclose(length, np.linalg.norm(kp[:, J[a_]] - kp[:, J[b_]], axis=-1), atol=1e-9)
        foot = [J[knee], J[ankle], J[toe]]
        runs_f = _runs(contacts[:, f])
        release = np.zeros(len(kp), bool)  # after a contact the foot returns over as many frames as it was held
        for r, (a, b) in enumerate(runs_f):
            nxt = runs_f[r + 1][0] if r + 1 < len(runs_f) else len(kp)
            release[b : b + min(b - a, nxt - b)] = True
            off = np.abs(locked[b - 1 : nxt, J[ankle], 0] - kp[b - 1 : nxt, J[ankle], 0])
            assert (np.diff(off) <= 1e-12).all(), "the held offset must only shrink after the contact"
            step = np.abs(np.diff(locked[b - 1 : nxt, J[ankle], 0])).max(initial=0.0)
            own = np.abs(np.diff(kp[b - 1 : nxt, J[ankle], 0])).max(initial=0.0)
            assert step <= own + 0.002 * 2, f"the foot snaps back: {step:.4f} a frame vs its own {own:.4f}"
        free = ~contacts[:, f] & ~release
        np.testing.assert_array_equal(locked[free][:, foot], kp[free][:, foot])  # away from contacts: untouched
    assert runs >= 6
    leg_joints = [J[n] for leg in legs for n in leg[1:]]
    others = [j for j in range(N_JOINTS) if j not in leg_joints]
    np.testing.assert_array_equal(locked[:, others], kp[:, others])  # hips, torso, arms untouched


# --- the real-teacher data set ---------------------------------------------------------------------


def test_a_real_teacher_set_from_synthetic_motions(tmp_path, fake_deb, one_thread):  # noqa: F811
    from generator.contract.poses import PoseSequence
    from generator.music import load_features
    from train.data.datasets import load_synthetic
    from train.corpus.real_music import build_corpus, write_real_set

    debs, manifest = fake_deb
    build_corpus(tmp_path / "corpus", debs, manifest, log=lambda m: None)
    song = write_drum_song(tmp_path / "ballroom.wav", 8.0, SAMPLE_RATE)
    held = HELD_OUT_BALLROOM[0]
    motions = [
        dancer(10.0, name="synthetic/hiphop"),
        dancer(10.0, moves=(0.5,), name="synthetic/jazz", style="jazz"),
        dancer(
            6.0,
            moves=(0.55,),
            name="ballroom/DANCE_C_1",
            style="cha-cha",
            source="ballroom",
            music=song,
            music_offset_s=0.5,
        ),
        dancer(6.0, name=f"ballroom/{held}", style="rumba", source="ballroom", music=song),
    ]
    before = [m.name for m in motions]
    data = write_real_set(
        tmp_path / "corpus",
        tmp_path / "set",
        seeds=2,
        val_fraction=0.0,
        teacher="real",
        motions=motions,
        log=lambda m: None,
    )
    assert [m.name for m in motions] == before  # the caller's list is left alone
    assert data["styles"] == ["cha-cha", "hiphop", "jazz"] and data["config"]["teacher"] == "real"
    songs = [it for it in data["items"] if not it["song"].startswith("ballroom_")]
    assert len(songs) == 2 * 3 * 2  # songs x styles x seeds
    assert {(it["song"], it["style"]) for it in songs} == {
        (s, st) for s in ("fake_a", "fake_b") for st in ("cha-cha", "hiphop", "jazz")
    }
    extra = [it for it in data["items"] if it["song"].startswith("ballroom_")]
    assert [(it["song"], it["style"]) for it in extra] == [("ballroom_DANCE_C_1", "cha-cha")]
    assert held not in json.dumps(data) and "rumba" not in json.dumps(data)
    assert not any(held in p.name for p in (tmp_path / "set").rglob("*"))
    for it in data["items"]:
        dance = PoseSequence.load(tmp_path / "set" / it["dance"])
        features = load_features(tmp_path / "set" / it["features"])
        assert len(dance) == len(features) and np.isfinite(dance.keypoints).all(), it["dance"]
        assert dance.style == it["style"]
    assert len(PoseSequence.load(tmp_path / "set" / extra[0]["dance"])) == 180  # 6 s danced to its own song
    clips = load_synthetic(tmp_path / "set", "train")
    assert len(clips) == len(data["items"]) == 13
    a = [c for c in clips if c.song == "fake_a" and c.style == "hiphop"]
    assert len(a) == 2 and len(a[0]) == 180
    assert np.abs(a[0].poses.keypoints - a[1].poses.keypoints).mean() > 1.0  # two seeds, two dances


def test_the_real_teacher_needs_motions_or_their_folder(tmp_path):
    from train.corpus.real_music import write_real_set

    corpus = tmp_path / "corpus"
    corpus.mkdir()
    (corpus / "corpus.json").write_text(json.dumps({"songs": []}))
    with pytest.raises(InputError, match="motion_root"):
        write_real_set(corpus, tmp_path / "set", teacher="real", log=lambda m: None)
    with pytest.raises(InputError, match="no real motion"):  # every clip held out
        write_real_set(
            corpus,
            tmp_path / "set",
            teacher="real",
            log=lambda m: None,
            motions=[dancer(2.0, name=f"ballroom/{HELD_OUT_BALLROOM[0]}", source="ballroom")],
        )
    assert not (tmp_path / "set").exists()
