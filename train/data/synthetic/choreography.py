"""A rule-based choreographer: dances any music in popping, locking or anime style.

From the (T, 36) music features it takes the tracked beats, the onset strength and the
RMS loudness. On every beat the dancer reaches a key pose of the current move; between
beats it travels with the style's easing, so the body is still at each beat (the
paper's dance beat). Intensity follows the RMS: louder music gives bigger, faster moves
and unlocks the big ones (jumps, knee drops). Poses come from ``body.forward`` (fixed
bone lengths, joint limits, feet on the floor unless jumping). Each seed is a different
dancer: body proportions, easing and timing feel, move preferences and handedness.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.ndimage import uniform_filter1d
from scipy.special import betainc

from generator.contract.constants import FPS, ONSET, RMS
from generator.music import beats_from_features
from generator.contract.poses import PoseSequence
from train.data.synthetic.body import HEIGHT_FRACTION, N_PARAMS, NEUTRAL, P, Body, clip_pose, forward
from train.data.synthetic.moves import (
    EASING,
    GROOVE,
    GROOVE_EASING,
    HOLD_ACCENT,
    KEY_SHIFT,
    LOUD_PEAK_SPEED,
    MOVES,
    STYLES,
    Move,
)

MAX_STEP = 0.10  # no joint moves more than this many body heights in one frame
MIN_PEAK_SPEED = 0.07  # body heights per second: the least mean joint speed between beats
BEATS_PER_BAR = 4
# Parameters that a key pose scales by the intensity (travel and jumps are set apart).
_SCALED = [P[n] for n in P if n not in ("root_x", "lift")]
_MIRROR = np.arange(N_PARAMS)
for _a, _b in (
    ("r_shoulder", "l_shoulder"),
    ("r_elbow", "l_elbow"),
    ("r_wrist", "l_wrist"),
    ("r_hip", "l_hip"),
    ("r_knee", "l_knee"),
    ("r_shrug", "l_shrug"),
):
    _MIRROR[P[_a]], _MIRROR[P[_b]] = P[_b], P[_a]
_NEGATE = [P[n] for n in ("root_x", "lean", "turn", "head_tilt", "head_turn")]


@dataclasses.dataclass(frozen=True)
class Dancer:
    """What makes one dancer's take on a style their own."""

    body: Body
    easing: tuple[float, float]
    lag_frames: float  # timing feel: ahead (<0) or behind (>0) the beat
    preferences: tuple[float, ...]  # weight of each move of the style
    left_handed: float  # probability of mirroring a move
    amplitude: float  # overall size of the moves

    @staticmethod
    def random(style: str, seed: int, body: Body | None = None) -> "Dancer":
        rng = np.random.default_rng([seed, STYLES.index(style)])
        a, b = EASING[style]
        k = rng.uniform(0.9, 1.1, 2)
        moves = MOVES[style]
        prefs = rng.dirichlet(np.full(len(moves), 1.5)) * np.array([m.weight for m in moves])
        return Dancer(
            body or Body.random(rng),
            (a * k[0], b * k[1]),
            float(rng.uniform(-0.5, 0.5)),
            tuple(prefs / prefs.sum()),
            float(rng.uniform(0.2, 0.8)),
            float(rng.uniform(0.85, 1.1)),
        )


def beat_grid(features: np.ndarray, fps: float = FPS) -> np.ndarray:
    """Beat positions in (fractional) frames covering the whole song and one beat beyond
    each end; gaps the tracker left are filled, songs without beats get 120 BPM."""
    T = len(features)
    frames = beats_from_features(features, fps) * fps - 0.5
    if len(frames) >= 2:
        period = float(np.median(np.diff(frames)))
    else:
        period = fps / 2.0
        frames = np.array([0.0]) if len(frames) == 0 else frames
    period = max(period, fps * 60 / 200)
    filled = [frames[0]]
    for f in frames[1:]:
        gap = f - filled[-1]
        n = max(1, int(round(gap / period)))
        filled.extend(filled[-1] + gap * np.arange(1, n + 1) / n)
    grid = np.asarray(filled)
    before = grid[0] - period * np.arange(int(np.ceil((grid[0] + period) / period)), 0, -1)
    after = grid[-1] + period * np.arange(1, int(np.ceil((T - grid[-1]) / period)) + 2)
    return np.concatenate([before, grid, after])


def intensity_curve(features: np.ndarray, fps: float = FPS) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame loudness (0..1, a second's average RMS relative to the song's loud parts)
    and onset accent (0..1)."""
    rms = uniform_filter1d(features[:, RMS].astype(np.float64), size=max(1, int(fps)), mode="nearest")
    loud = np.percentile(rms, 95) + 1e-8
    onset = features[:, ONSET].astype(np.float64)
    return np.clip(rms / loud, 0, 1), np.clip(onset / (np.percentile(onset, 98) + 1e-8), 0, 1)


def _at(curve: np.ndarray, frames: np.ndarray) -> np.ndarray:
    return curve[np.clip(np.round(frames).astype(int), 0, len(curve) - 1)]


def _key_pose(key: dict, amp: float, mirror: bool) -> tuple[np.ndarray, float, float | None]:
    q = NEUTRAL.copy()
    for name, value in key.items():
        if name in P:
            q[P[name]] = value
    q[_SCALED] = NEUTRAL[_SCALED] + amp * (q[_SCALED] - NEUTRAL[_SCALED])
    step = key.get("step")
    if mirror:
        q = q[_MIRROR]
        q[_NEGATE] *= -1
        step = None if step is None else -step
    return q, float(key.get("hop", 0.0)), step


def _plan_keys(
    style: str, dancer: Dancer, n_beats: int, loud: np.ndarray, accent: np.ndarray, phase: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """(n_beats, P) key poses, (n_beats, P) groove offsets, (n_beats,) hop heights, and the
    move of each bar."""
    moves: tuple[Move, ...] = MOVES[style]
    prefs = np.asarray(dancer.preferences)
    keys = np.tile(NEUTRAL, (n_beats, 1))
    hops = np.zeros(n_beats)
    groove = np.zeros((n_beats, N_PARAMS))
    names, x = [], 0.0
    start = phase - BEATS_PER_BAR if phase else 0
    previous = -1
    for bar_start in range(start, n_beats, BEATS_PER_BAR):
        beats = [b for b in range(bar_start, bar_start + BEATS_PER_BAR) if 0 <= b < n_beats]
        level = float(np.mean(loud[beats]))
        allowed = np.array([level >= m.min_intensity for m in moves], float) + 1e-6
        w = prefs * allowed
        if previous >= 0 and rng.random() < 0.75:
            w[previous] *= 0.15  # mostly a new move each bar
        choice = int(rng.choice(len(moves), p=w / w.sum()))
        previous = choice
        move = moves[choice]
        names.append(move.name)
        mirror = bool(rng.random() < dancer.left_handed)
        for i, b in enumerate(range(bar_start, bar_start + BEATS_PER_BAR)):
            if not 0 <= b < n_beats:
                continue
            amp = dancer.amplitude * (0.4 + 0.6 * loud[b] ** 1.5) * (0.9 + 0.2 * accent[b])
            key = move.keys[i % len(move.keys)]
            q, hop, step = _key_pose(key, min(amp, 1.15), mirror)
            if i > 0 and key == move.keys[(i - 1) % len(move.keys)]:
                for name, size in HOLD_ACCENT[style]:
                    q[P[name]] += size
            x = 0.6 * x if step is None else step * (0.5 + 0.5 * loud[b])
            q[P["root_x"]] = x
            for name, size in GROOVE[style]:
                groove[b, P[name]] = size * (0.7 + 0.3 * loud[b]) * ((b - phase) % 2 == 0)
            keys[b] = q
            hops[b] = hop * 0.07 * (0.4 + 0.6 * loud[b])
    return clip_pose(keys), groove, hops, names


def _trajectory(keys, groove, hops, grid, T, style: str, easing) -> np.ndarray:
    """(T, P) poses: eased transitions between successive keys, plus the style's groove
    (with its own easing), plus hops between beats; then the joint limits."""
    t = np.arange(T, dtype=np.float64)
    k = np.clip(np.searchsorted(grid, t, side="right") - 1, 0, len(grid) - 2)
    u = np.clip((t - grid[k]) / (grid[k + 1] - grid[k]), 0, 1)
    e = betainc(easing[0], easing[1], u)[:, None]
    g = betainc(*GROOVE_EASING[style], u)[:, None]
    q = keys[k] * (1 - e) + keys[k + 1] * e + groove[k] * (1 - g) + groove[k + 1] * g
    q[:, P["lift"]] = hops[k] * np.sin(np.pi * u) ** 2
    return clip_pose(q)


def _fit_speed(keys, groove, hops, grid, T, dancer: Dancer, size, loud, style: str, iters: int = 5) -> np.ndarray:
    """Scale key-to-key changes so that the energy follows the music: between two beats the
    mean joint speed peaks near a target that grows with the loudness (from MIN_PEAK_SPEED,
    enough to mark every beat, to LOUD_PEAK_SPEED), and no joint moves more than MAX_STEP
    body heights a frame."""
    height = HEIGHT_FRACTION * size[1]
    target = MIN_PEAK_SPEED + (LOUD_PEAK_SPEED[style] - MIN_PEAK_SPEED) * loud**1.5
    t = np.arange(1, T)
    beat = np.clip(np.searchsorted(grid, t - 0.5, side="right") - 1, 0, len(grid) - 2)
    for i in range(iters + 8):
        kp = forward(_trajectory(keys, groove, hops, grid, T, style, dancer.easing), dancer.body, size)
        step = np.linalg.norm(np.diff(kp, axis=0), axis=-1) / height  # (T-1, 21)
        worst, peak = np.zeros(len(grid)), np.full(len(grid), np.inf)
        np.maximum.at(worst, beat, step.max(-1))
        seen = np.zeros(len(grid), bool)
        seen[beat] = True
        peak[seen] = 0
        np.maximum.at(peak, beat, step.mean(-1) * FPS)
        ratio = np.ones(len(grid))
        moving = seen & (peak > 1e-4)
        ratio[moving] = np.clip(target[moving] / peak[moving], 0.6, 3.0)
        ratio[np.abs(ratio - 1) < 0.05] = 1.0
        fast = worst > MAX_STEP * 0.97
        ratio[fast] = MAX_STEP * 0.95 / worst[fast]
        if np.allclose(ratio, 1) or (i >= iters and not fast.any()):
            break
        if i >= iters:  # the last passes only enforce the speed limit
            ratio = np.where(fast, ratio, 1.0)
        for b in np.flatnonzero(ratio != 1):
            keys[b + 1] = clip_pose(keys[b] + ratio[b] * (keys[b + 1] - keys[b]))
            hops[b] *= min(ratio[b], 1.0)
    return keys


def choreograph_params(
    features: np.ndarray, style: str, seed: int = 0, size=(256, 256), body: Body | None = None, fps: float = FPS
) -> tuple[np.ndarray, Dancer, list[str]]:
    """(T, P) pose parameters of a dance to ``features``; also the dancer and its moves."""
    if style not in MOVES:
        raise ValueError(f"unknown style {style!r}; known: {', '.join(STYLES)}")
    features = np.asarray(features, np.float32)
    T = len(features)
    dancer = Dancer.random(style, seed, body)
    rng = np.random.default_rng([seed, STYLES.index(style), 1])
    grid = beat_grid(features, fps) + dancer.lag_frames + KEY_SHIFT[style] * fps / FPS
    loud, accent = intensity_curve(features, fps)
    loud_b, accent_b = _at(loud, grid), _at(accent, grid)
    # Bars start on the beat phase with the strongest onsets (the likely downbeat).
    inside = np.flatnonzero((grid >= 0) & (grid < T))
    strength = [
        accent_b[inside[p::BEATS_PER_BAR]].mean() if len(inside[p::BEATS_PER_BAR]) else 0.0
        for p in range(BEATS_PER_BAR)
    ]
    phase = int((inside[0] if len(inside) else 0) + np.argmax(strength)) % BEATS_PER_BAR
    keys, groove, hops, names = _plan_keys(style, dancer, len(grid), loud_b, accent_b, phase, rng)
    keys = _fit_speed(keys, groove, hops, grid, T, dancer, size, loud_b, style)
    return _trajectory(keys, groove, hops, grid, T, style, dancer.easing), dancer, names


def choreograph(
    features: np.ndarray,
    style: str,
    seed: int = 0,
    size: tuple[int, int] = (256, 256),
    body: Body | None = None,
    fps: float = FPS,
) -> PoseSequence:
    """A ``PoseSequence`` (T = len(features) frames at ``fps``, pixels in ``size``) dancing
    ``style`` ('popping', 'locking' or 'anime') to the music whose features are given."""
    q, dancer, names = choreograph_params(features, style, seed, size, body, fps)
    kp = forward(q, dancer.body, size)
    meta = {
        "generator": "rule-based choreographer",
        "seed": int(seed),
        "moves": names,
        "body": dataclasses.asdict(dancer.body),
        "lag_frames": dancer.lag_frames,
    }
    return PoseSequence(kp, np.ones(kp.shape[:2], np.float32), fps, size, style, meta)
