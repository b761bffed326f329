"""Dance-quality metrics: beats, intensity, 2D kinetic features, whole-body motion and the
measures real dancers are judged by (``train.evaluation.distances`` compares sets of features).

Conventions shared by every function here:

* Poses are a ``PoseSequence`` or a (T, 21, 2) array, in pixels or already normalized; they
  are always brought to body-centred units first (``skeleton.normalize``: height 1, mid hip
  at 0), so a metric does not depend on image size.
* Pose frame t is shown while music-feature frame t plays, i.e. during [t/fps, (t+1)/fps);
  its time stamp is the frame's middle, (t + 0.5)/fps, the same stamp
  ``generator.music.beats_from_features`` gives a flagged beat. All times are in seconds.
* Motion magnitude (speed) at frame t: the mean over joints of the central-difference
  velocity |x[t+1] - x[t-1]| / 2 * fps, in body heights per second, lightly Gaussian-smoothed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d, uniform_filter1d

from generator.contract.constants import FPS, ONSET, RMS
from generator.music import beats_from_features, track_beats
from generator.contract.poses import PoseSequence
from generator.contract.skeleton import N_JOINTS, normalize


# --- poses -----------------------------------------------------------------------------


def normalized_keypoints(poses: PoseSequence | np.ndarray, confidence: np.ndarray | None = None) -> np.ndarray:
    """(T, 21, 2) float64 body-centred keypoints; missing joints are filled from the
    previous frame (or the next) so a dropout does not count as motion."""
    if isinstance(poses, PoseSequence):
        kp, cf = poses.keypoints, poses.confidence
    else:
        kp = np.asarray(poses, np.float32)
        cf = np.ones(kp.shape[:2], np.float32) if confidence is None else np.asarray(confidence, np.float32)
    if kp.ndim != 3 or kp.shape[1:] != (N_JOINTS, 2):
        raise ValueError(f"poses must have shape (T, {N_JOINTS}, 2), got {kp.shape}")
    try:
        out, _, _ = normalize(kp, cf)
    except ValueError:  # no torso anywhere: keep the units it came in
        out = np.where((cf > 0)[..., None], kp, 0)
    out = out.astype(np.float64)
    present = cf > 0
    for j in range(N_JOINTS):
        idx = np.flatnonzero(present[:, j])
        if len(idx) == 0 or len(idx) == len(out):
            continue
        # nearest present frame at or before t (or the first present one)
        src = np.maximum.accumulate(np.where(present[:, j], np.arange(len(out)), -1))
        src = np.where(src < 0, idx[0], src)
        out[:, j] = out[src, j]
    return out


def motion_speed(poses, fps: float = FPS, smooth_frames: float = 1.0) -> np.ndarray:
    """(T,) motion magnitude: mean joint speed in body heights per second (see module doc)."""
    kp = normalized_keypoints(poses)
    if len(kp) < 2:
        return np.zeros(len(kp))
    vel = np.gradient(kp, axis=0) * fps  # central differences, one-sided at the ends
    speed = np.linalg.norm(vel, axis=-1).mean(-1)
    return gaussian_filter1d(speed, smooth_frames, mode="nearest") if smooth_frames > 0 else speed


# --- beats -----------------------------------------------------------------------------


@dataclass
class DanceBeatConfig:
    """A dance beat is a frame where the movement drastically slows down: a local minimum
    of the motion speed that lies at least ``min_drop`` (a fraction) below the highest speed
    of the preceding ``window`` seconds, where that peak is at least ``min_peak`` heights/s
    (so a dancer standing still has no beats)."""

    window: float = 0.35
    min_drop: float = 0.5  # the speed at least halves: 'drastically slows down'
    min_peak: float = 0.05
    smooth_frames: float = 1.0


def dance_beats(poses, fps: float = FPS, config: DanceBeatConfig | None = None) -> np.ndarray:
    """Dance-beat times (s, frame middles) of a pose sequence, by ``DanceBeatConfig``'s rule."""
    cfg = config or DanceBeatConfig()
    s = motion_speed(poses, fps, cfg.smooth_frames)
    w = max(1, int(round(cfg.window * fps)))
    beats = []
    for t in range(1, len(s) - 1):
        if not (s[t] <= s[t - 1] and s[t] < s[t + 1]):
            continue
        peak = s[max(0, t - w) : t].max()
        if peak >= cfg.min_peak and peak - s[t] >= cfg.min_drop * peak:
            beats.append(t)
    return (np.asarray(beats, np.float64) + 0.5) / fps


def music_beats(features: np.ndarray, fps: float = FPS) -> np.ndarray:
    """Music-beat times (s): librosa's beat tracker run on the onset-strength column, as the
    (T, 36) features' beat flags already hold; re-tracked from the onsets if no flag is set."""
    beats = beats_from_features(features, fps)
    if len(beats) == 0:
        _, beats = track_beats(np.asarray(features)[:, ONSET], fps)
    return np.asarray(beats, np.float64)


def match_beats(music: np.ndarray, dance: np.ndarray, tolerance: float) -> int:
    """Number of one-to-one (music beat, dance beat) pairs at most ``tolerance`` s apart,
    matched greedily from the closest pair: Ba of the beat hit rate."""
    music, dance = np.asarray(music, float), np.asarray(dance, float)
    if len(music) == 0 or len(dance) == 0:
        return 0
    d = np.abs(music[:, None] - dance[None, :])
    pairs = np.argwhere(d <= tolerance + 1e-9)
    order = np.argsort(d[pairs[:, 0], pairs[:, 1]], kind="stable")
    used_m, used_d, n = set(), set(), 0
    for i, j in pairs[order]:
        if i not in used_m and j not in used_d:
            used_m.add(i)
            used_d.add(j)
            n += 1
    return n


def beat_hit_rate(music: np.ndarray, dance: np.ndarray, tolerance: float = 0.1) -> tuple[int, int]:
    """The paper's beat hit: returns (Ba, Bm), Ba = music beats matched one-to-one by a dance
    beat within ``tolerance`` seconds, Bm = number of music beats. Over a corpus the rate is
    sum(Ba) / sum(Bm) ("given all the music and generated dances, we gather ... Ba/Bm")."""
    return match_beats(music, dance, tolerance), int(len(music))


def beat_align_score(music: np.ndarray, dance: np.ndarray, sigma: float = 0.1, over: str = "music") -> float:
    """Beat Align Score, sigma in seconds.

    ``over="music"`` (Bailando): mean over music beats m of exp(-min_d (m - d)^2 / (2 sigma^2)),
    d over dance beats. ``over="dance"`` (AIST++/FACT): the same with the roles swapped, mean
    over dance beats of the distance to the nearest music beat. 1 = every beat lands exactly;
    0 when the set averaged over is non-empty and the other is empty; NaN if the averaged set is empty.
    """
    music, dance = np.asarray(music, float), np.asarray(dance, float)
    if over not in ("music", "dance"):
        raise ValueError(f"over must be 'music' or 'dance', got {over!r}")
    ref, other = (music, dance) if over == "music" else (dance, music)
    if len(ref) == 0:
        return float("nan")
    if len(other) == 0:
        return 0.0
    d2 = ((ref[:, None] - other[None, :]) ** 2).min(axis=1)
    return float(np.exp(-d2 / (2 * sigma**2)).mean())


# --- intensity -------------------------------------------------------------------------


def sliding_mean(x: np.ndarray, window_frames: int) -> np.ndarray:
    return uniform_filter1d(np.asarray(x, np.float64), max(1, int(window_frames)), mode="nearest")


def intensity_curves(
    features: np.ndarray, poses, fps: float = FPS, window: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """(music, dance) intensity, each (T,): the RMS column of the music features and the
    motion speed, each averaged over a centred sliding window of ``window`` seconds (the
    paper's Fig. 4). Both are cut to the shorter length."""
    speed = motion_speed(poses, fps)
    n = min(len(speed), len(features))
    w = int(round(window * fps))
    return sliding_mean(np.asarray(features)[:n, RMS], w), sliding_mean(speed[:n], w)


def intensity_correlation(features: np.ndarray, poses, fps: float = FPS, window: float = 1.0) -> float:
    """Pearson correlation of the music and dance intensity curves (1 = the dance's energy
    follows the music's loudness exactly; NaN if either curve is constant)."""
    m, d = intensity_curves(features, poses, fps, window)
    if m.std() < 1e-12 or d.std() < 1e-12:
        return float("nan")
    return float(np.corrcoef(m, d)[0, 1])


# --- kinetic features (2D) -------------------------------------------------------------


def kinetic_features_2d(poses, fps: float = FPS) -> np.ndarray:
    """(63,) kinetic features of a 2D dance, AIST++/Bailando's 72-d kinetic features brought
    to 2D: per joint, the mean horizontal kinetic energy 0.5 mean(vx^2), the mean vertical
    kinetic energy 0.5 mean(vy^2) (unit mass, body heights per second) and the energy
    expenditure mean |a| (acceleration magnitude, heights/s^2), joint-major."""
    kp = normalized_keypoints(poses)
    if len(kp) < 3:
        raise ValueError("kinetic features need at least 3 frames")
    v = np.gradient(kp, axis=0) * fps
    a = np.gradient(v, axis=0) * fps
    kx = 0.5 * (v[..., 0] ** 2).mean(0)
    ky = 0.5 * (v[..., 1] ** 2).mean(0)
    ee = np.linalg.norm(a, axis=-1).mean(0)
    return np.stack([kx, ky, ee], axis=1).reshape(-1)


# --- whole-body motion -----------------------------------------------------------------

# Joint groups of the whole-body measures (contract indices, by name).
_ANKLES = ("r_ankle", "l_ankle")


def bone_length_cv(poses, confidence: np.ndarray | None = None) -> np.ndarray:
    """(N_LIMBS,) coefficient of variation (std / mean over frames) of each limb's length in
    pixels: 0 for a rigid skeleton. Limbs missing in more than half the frames get NaN."""
    from generator.contract.skeleton import LIMBS

    if isinstance(poses, PoseSequence):
        kp, cf = poses.keypoints.astype(np.float64), poses.confidence
    else:
        kp = np.asarray(poses, np.float64)
        cf = np.ones(kp.shape[:2]) if confidence is None else np.asarray(confidence)
    out = np.full(len(LIMBS), np.nan)
    for i, (a, b) in enumerate(LIMBS):
        ok = (cf[:, a] > 0) & (cf[:, b] > 0)
        if ok.sum() < max(2, len(kp) // 2):
            continue
        length = np.linalg.norm(kp[ok, a] - kp[ok, b], axis=-1)
        out[i] = length.std() / max(length.mean(), 1e-9)
    return out


def whole_body_motion(poses, fps: float = FPS) -> dict:
    """How much the whole body moves, in body heights (``normalize``'s units) and seconds:

    - ``hip_range_x`` / ``hip_range_y``: 5th-95th percentile range of the mid hip (travel, bounce);
    - ``hip_speed``, ``ankle_speed``: mean speed of the mid hip and of the two ankles (stepping);
    - ``joint_speed``: mean speed over all joints;
    - ``bone_cv_median`` / ``bone_cv_worst``: bone-length CV over limbs (0 = rigid).
    """
    from generator.contract.skeleton import J

    kp = normalized_keypoints(poses)
    hip = kp[:, J["mid_hip"]]
    lo, hi = np.percentile(hip, [5, 95], axis=0) if len(hip) else (np.zeros(2), np.zeros(2))
    vel = np.linalg.norm(np.gradient(kp, axis=0), axis=-1) * fps if len(kp) >= 2 else np.zeros(kp.shape[:2])
    ankles = [J[n] for n in _ANKLES]
    cv = bone_length_cv(poses)
    return {
        "hip_range_x": float(hi[0] - lo[0]),
        "hip_range_y": float(hi[1] - lo[1]),
        "hip_speed": float(vel[:, J["mid_hip"]].mean()),
        "ankle_speed": float(vel[:, ankles].mean()),
        "joint_speed": float(vel.mean()),
        "bone_cv_median": float(np.nanmedian(cv)) if np.isfinite(cv).any() else float("nan"),
        "bone_cv_worst": float(np.nanmax(cv)) if np.isfinite(cv).any() else float("nan"),
    }


# --- motion against real dancers --------------------------------------------------------
# How real dancers are measured, in the units of the motion check (its smoothing, body
# height and speeds are the reference): pixel poses (T, 21, 2), x right, y down, smoothed over
# time with a Gaussian of sigma 2 frames, divided by the clip's body height (top of the head
# to the lowest foot point, median over frames). Speeds are in body heights per second.

from generator.contract.skeleton import J  # noqa: E402
from generator.feet import ContactRule, ground_line  # noqa: E402

REAL_SMOOTH_FRAMES = 2.0
_HEAD_TOP = ("nose", "r_ear", "l_ear")
_FOOT_POINTS = ("r_ankle", "l_ankle", "r_big_toe", "l_big_toe")
_WRISTS = ("r_wrist", "l_wrist")
# (ankle, big toe) of the right and the left foot: the order of contact_labels' columns.
FEET = (("r_ankle", "r_big_toe"), ("l_ankle", "l_big_toe"))
# A foot bears weight when its lowest point is this close to the ground line (body heights)
# and it moves up or down slower than this (body heights per second).
# One rule with generator.feet (which pins feet at generation): its numbers, here measured on
# poses with confidences and, optionally, a ground line that drifts.
CONTACT_HEIGHT = ContactRule.ground_band
CONTACT_VERTICAL_SPEED = ContactRule.vertical_speed
GROUND_PERCENTILE = ContactRule.ground_percentile  # the ground line: this percentile of the lowest foot point's y
REACH_PERCENTILE = 95
LIFT_PERCENTILE = 90
# Skating is a ratio to the ankles' median speed; below this (body heights/s) the feet hardly
# move at all and the ratio would be noise over noise (the ankle-speed figure tells that case).
SKATING_MIN_ANKLE_SPEED = 0.02


def _pose_arrays(kp, cf=None) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(kp, PoseSequence):
        kp, cf = kp.keypoints, kp.confidence if cf is None else cf
    kp = np.asarray(kp, np.float64)
    if kp.ndim != 3 or kp.shape[1:] != (N_JOINTS, 2):
        raise ValueError(f"poses must have shape (T, {N_JOINTS}, 2), got {kp.shape}")
    cf = np.ones(kp.shape[:2]) if cf is None else np.asarray(cf, np.float64)
    return kp, cf


def _fill_missing(kp: np.ndarray, cf: np.ndarray) -> np.ndarray:
    """Missing joints (confidence 0) take the nearest earlier present frame (or the first
    present one), so a dropout does not count as motion. Joints never present stay as given."""
    out = kp.copy()
    present = cf > 0
    frames = np.arange(len(kp))
    for j in range(kp.shape[1]):
        idx = np.flatnonzero(present[:, j])
        if len(idx) in (0, len(kp)):
            continue
        src = np.maximum.accumulate(np.where(present[:, j], frames, -1))
        out[:, j] = out[np.where(src < 0, idx[0], src), j]
    return out


def gaussian_smooth(kp: np.ndarray, sigma_frames: float = REAL_SMOOTH_FRAMES) -> np.ndarray:
    """Gaussian smoothing along time (axis 0), edges padded with the first / last frame; the
    kernel reaches int(3 sigma) frames each way, as motion-check's does."""
    x = np.asarray(kp, np.float64)
    if sigma_frames <= 0 or len(x) < 2:
        return x.copy()
    return gaussian_filter1d(x, sigma_frames, axis=0, mode="nearest", radius=max(1, int(3 * sigma_frames)))


def body_height(kp: np.ndarray, cf: np.ndarray | None = None) -> float:
    """Top of the head (least y of nose and ears) to the lowest foot point (greatest y of the
    ankles and big toes), median over frames, in the poses' units; only present joints count."""
    kp, cf = _pose_arrays(kp, cf)
    y = kp[..., 1]
    top_idx, foot_idx = [J[n] for n in _HEAD_TOP], [J[n] for n in _FOOT_POINTS]
    top = np.where(cf[:, top_idx] > 0, y[:, top_idx], np.inf).min(1)
    bottom = np.where(cf[:, foot_idx] > 0, y[:, foot_idx], -np.inf).max(1)
    ok = np.isfinite(top) & np.isfinite(bottom)
    if not ok.any():
        raise ValueError("no frame shows both a head point and a foot point: no body height")
    return float(np.median(np.maximum(bottom[ok] - top[ok], 1e-6)))


def _in_body_heights(kp, cf, sigma_frames: float) -> tuple[np.ndarray, np.ndarray]:
    """Gap-filled, smoothed poses divided by the (smoothed) body height, and the confidence."""
    kp, cf = _pose_arrays(kp, cf)
    smooth = gaussian_smooth(_fill_missing(kp, cf), sigma_frames)
    return smooth / body_height(smooth, cf), cf


def _present(cf: np.ndarray, names) -> list[int]:
    return [J[n] for n in names if (cf[:, J[n]] > 0).any()]


def _foot_tracks(norm: np.ndarray, cf: np.ndarray, fps: float, ground_window_s: float | None):
    """The contact rule's labels (T, 2) of each foot, its centre's velocity (T, 2, 2) and its
    lowest point's height above the ground line (T, 2; inf for a foot never present)."""
    feet = [[J[n] for n in foot if (cf[:, J[n]] > 0).any()] for foot in FEET]
    lowest = np.stack([norm[:, f, 1].max(1) if f else np.full(len(norm), -np.inf) for f in feet], 1)
    ground = ground_line(lowest.max(1), fps, ground_window_s, GROUND_PERCENTILE, pad="edge")
    labels, velocity = [], []
    for k, f in enumerate(feet):
        if not f:
            labels.append(np.zeros(len(norm), bool))
            velocity.append(np.zeros((len(norm), 2)))
            continue
        centre = norm[:, f].mean(1)
        v = np.gradient(centre, axis=0) * fps if len(norm) > 1 else np.zeros_like(centre)
        # y grows downward: the height above the ground is ground - y (below the line counts as down)
        labels.append((ground - lowest[:, k] < CONTACT_HEIGHT) & (np.abs(v[:, 1]) < CONTACT_VERTICAL_SPEED))
        velocity.append(v)
    return np.stack(labels, 1), np.stack(velocity, 1), ground[..., None] - lowest


def contact_sideways_speeds(
    kp, cf: np.ndarray | None = None, fps: float = FPS, ground_window_s: float | None = None
) -> np.ndarray:
    """Sideways speed (body heights/s) of each weight-bearing (foot, frame): the samples whose
    median is the skating figure's numerator."""
    norm, cf = _in_body_heights(kp, cf, REAL_SMOOTH_FRAMES)
    contact, foot_v, _ = _foot_tracks(norm, cf, fps, ground_window_s)
    return np.abs(foot_v[..., 0])[contact]


def contact_labels(
    kp,
    cf: np.ndarray | None = None,
    fps: float = FPS,
    sigma_frames: float = REAL_SMOOTH_FRAMES,
    ground_window_s: float | None = None,
) -> np.ndarray:
    """(T, 2) bool, (right, left) foot weight-bearing: its lowest point (ankle or big toe) within
    ``CONTACT_HEIGHT`` body heights of the ground line and its vertical speed under
    ``CONTACT_VERTICAL_SPEED`` body heights/s, measured on the smoothed poses."""
    norm, cf = _in_body_heights(kp, cf, sigma_frames)
    return _foot_tracks(norm, cf, fps, ground_window_s)[0]


def joint_motion(kp, cf: np.ndarray | None = None, fps: float = FPS, sigma_frames: float = REAL_SMOOTH_FRAMES) -> dict:
    """Each joint's own figures, (21,) each, NaN for a joint never present, in body heights:
    ``spread`` the std over time of its position about the mid hip (the mid hip's own: 0), mean
    over x / y (``real_motion_stats``' ``spread`` is its mean over the joints present);
    ``speed`` its median speed over frames, per second."""
    norm, cf = _in_body_heights(kp, cf, sigma_frames)
    hip = J["mid_hip"]
    speed = np.median(np.linalg.norm(np.diff(norm, axis=0), axis=-1), 0) * fps if len(norm) > 1 else np.zeros(N_JOINTS)
    speed[~(cf > 0).any(0)] = np.nan
    return {"spread": _spread_of(norm - norm[:, hip : hip + 1], cf), "speed": speed}


def _spread_of(centred: np.ndarray, cf: np.ndarray) -> np.ndarray:
    out = centred.std(0).mean(-1)
    out[~(cf > 0).any(0)] = np.nan
    return out


def real_motion_stats(
    kp,
    cf: np.ndarray | None = None,
    fps: float = FPS,
    sigma_frames: float = REAL_SMOOTH_FRAMES,
    ground_window_s: float | None = None,
) -> dict:
    """How a dance moves, in the units real dancers are measured in:

    - ``hip``, ``wrists``, ``ankles``: median speed of the mid hip / of both wrists / of both
      ankles over frames (forward differences, as motion-check), body heights per second;
    - ``spread``: std over time of the hip-centred joints, mean over the 21 joints and x / y;
    - ``reach``: 95th percentile over frames of the farthest wrist or ankle from the mid hip;
    - ``skating``: median sideways speed of weight-bearing feet (see ``contact_labels``; both
      feet's frames pooled) over the median ankle speed: ~1 = feet slide as fast as they move,
      0 = planted; NaN when no foot ever bears weight;
    - ``contact_fraction``: share of (foot, frame) pairs that bear weight (0.5 = one foot down);
    - ``lift``: the ``LIFT_PERCENTILE``th percentile over (foot, frame) pairs of a foot's lowest
      point above the ground line: how high the feet go when they leave the floor;
    - ``bone_cv_median`` / ``bone_cv_worst``: bone-length CV of the raw poses over limbs.
    """
    kp, cf = _pose_arrays(kp, cf)
    norm, cf = _in_body_heights(kp, cf, sigma_frames)
    speed = np.linalg.norm(np.diff(norm, axis=0), axis=-1) * fps if len(norm) > 1 else np.zeros((1, N_JOINTS))
    hip = J["mid_hip"]
    median_of = lambda names: float(np.median(speed[:, idx])) if (idx := _present(cf, names)) else float("nan")  # noqa: E731
    centred = norm - norm[:, hip : hip + 1]
    limbs = _present(cf, _WRISTS + _ANKLES)
    reach = np.linalg.norm(centred[:, limbs], axis=-1).max(1) if limbs else np.full(len(norm), np.nan)
    contact, foot_v, height = _foot_tracks(norm, cf, fps, ground_window_s)
    ankles = median_of(_ANKLES)
    sideways = np.abs(foot_v[..., 0])[contact]
    skating = float(np.median(sideways) / max(ankles, SKATING_MIN_ANKLE_SPEED)) if len(sideways) else float("nan")
    cv = bone_length_cv(kp, cf)
    finite = np.isfinite(cv).any()
    return {
        "hip": median_of(("mid_hip",)),
        "wrists": median_of(_WRISTS),
        "ankles": ankles,
        "spread": float(np.nanmean(_spread_of(centred, cf))),
        "reach": float(np.percentile(reach, REACH_PERCENTILE)),
        "skating": skating,
        "contact_fraction": float(contact.mean()),
        "lift": float(np.percentile(height[np.isfinite(height)], LIFT_PERCENTILE))
        if np.isfinite(height).any()
        else float("nan"),
        "bone_cv_median": float(np.nanmedian(cv)) if finite else float("nan"),
        "bone_cv_worst": float(np.nanmax(cv)) if finite else float("nan"),
    }


def body_speed(
    kp, cf: np.ndarray | None = None, fps: float = FPS, sigma_frames: float = REAL_SMOOTH_FRAMES
) -> np.ndarray:
    """(T - 1,) whole-body speed: mean over present joints of the forward-difference speed of
    the smoothed poses, body heights per second (the speed-over-time plot's curve)."""
    norm, cf = _in_body_heights(kp, cf, sigma_frames)
    present = [j for j in range(N_JOINTS) if (cf[:, j] > 0).any()]
    return np.linalg.norm(np.diff(norm[:, present], axis=0), axis=-1).mean(1) * fps
