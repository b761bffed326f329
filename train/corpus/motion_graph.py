"""A teacher made of real motion: a motion graph of real dancers' clips (as ChoreoMaster
builds one), cut at their kinematic beats and retimed so that those beats land on a song's.

Each clip of ``train.data.real_motion`` is seen from a few camera angles and cut into segments
between consecutive kinematic beats (minima of the whole-body speed, ``train.evaluation.metrics.
dance_beats``). A dance to a song is a walk through the segments of one style: at each music
beat the next segment is drawn with a probability that falls with

- the seam: how far its first pose (and motion) is from where the dance is (a segment that
  follows on in its own clip has no seam; a jump to another one costs ``jump_cost`` more),
- its energy against the music's: loud beats draw fast segments (rank against rank),
- how far the hips would wander from home, and how recently the segment was danced.

The segment spans one or two music beats, time-warped linearly so that its beats land on
them, never faster or slower than ``min_stretch`` .. ``max_stretch`` of how it was danced.
Seams are blended by carrying the pose difference over ``blend_frames`` (no jump), and
weight-bearing feet are held still (``generator.feet``). Travel is kept (the hips move as
the clips do); y stays each clip's own, so the floor stays where it is.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from generator.contract.constants import FPS, ONSET, RMS
from generator.contract.poses import PoseSequence
from generator.contract.skeleton import J, N_JOINTS
from generator.feet import contact_labels, lock_feet
from train.evaluation.metrics import dance_beats, music_beats, motion_speed
from train.data.real_motion import LAYOUT_CENTRE, LAYOUT_HEIGHT

HIP = J["mid_hip"]
LAYOUT = {"centre": LAYOUT_CENTRE, "height": LAYOUT_HEIGHT}  # where the shipped generator's dancers stand


@dataclass
class MotionGraphConfig:
    views: tuple[float, ...] = (0.0, -30.0, 30.0)  # camera yaws each clip is seen from (degrees)
    min_stretch: float = 0.7  # danced duration / native duration: a person's own pace +-40 %
    max_stretch: float = 1.45
    beats_per_segment: tuple[int, ...] = (1, 2)
    min_segment_s: float = 0.2  # kinematic beats closer than this are one move
    max_segment_s: float = 1.6
    blend_frames: int = 8
    jump_cost: float = 0.12  # body heights: a jump to another clip costs this beyond its mismatch
    velocity_weight: float = 0.05  # per body height a second of motion mismatch at the seam
    stretch_weight: float = 0.15  # per unit of |log(stretch)|
    energy_weight: float = 0.6  # per unit of rank difference (0..1)
    home_radius: float = 0.35  # body heights the hips may wander freely
    home_weight: float = 1.0  # per body height beyond it
    repeat_weight: float = 0.3  # a segment danced in the last ``repeat_window`` picks
    repeat_window: int = 24
    temperature: float = 0.04
    lock_feet: bool = False  # real clips keep their own feet (ballroom glides); the generator pins them
    min_wrist_speed: float = 0.15  # body heights/s: clips whose wrists move less are left out (nearly still)
    # Street styles dance from the livelier part of their clips: the least energetic share of
    # each pool's segments is never drawn (the G1 and AIST++ jazz clips move hips and feet
    # less than half as much as street dancers filmed to these songs).
    calm_share: dict = field(default_factory=lambda: {"hiphop": 0.7, "jazz": 0.7})


@dataclass
class _Clip:
    name: str
    kp: np.ndarray  # (T, 21, 2) body heights, y down, median mid hip at 0
    cf: np.ndarray  # (T, 21)


@dataclass
class StylePool:
    """The segments of one style, as arrays over segments."""

    clips: list[_Clip] = field(default_factory=list)
    clip: list[int] = field(default_factory=list)  # segment -> clip index
    start: list[float] = field(default_factory=list)  # source frames (float, 30 fps)
    stop: list[float] = field(default_factory=list)
    successor: np.ndarray | None = None  # segment -> the next one of its clip, or -1
    pose0: np.ndarray | None = None  # (S, 21, 2) first pose, hip-centred
    pose1: np.ndarray | None = None  # (S, 21, 2) last pose, hip-centred
    vel0: np.ndarray | None = None  # (S, 21, 2) body heights/s at the start
    vel1: np.ndarray | None = None
    dx: np.ndarray | None = None  # (S,) the hips' sideways travel
    energy_rank: np.ndarray | None = None  # (S,) 0 = the calmest segment, 1 = the fastest

    @property
    def duration(self) -> np.ndarray:
        return (np.asarray(self.stop) - np.asarray(self.start)) / FPS


def _interp(x: np.ndarray, t: np.ndarray) -> np.ndarray:
    """x (T, ...) sampled at fractional frames t (clamped)."""
    t = np.clip(t, 0, len(x) - 1)
    i0 = np.floor(t).astype(int)
    i1 = np.minimum(i0 + 1, len(x) - 1)
    w = (t - i0).reshape(-1, *([1] * (x.ndim - 1)))
    return x[i0] * (1 - w) + x[i1] * w


def to_body_units(poses: PoseSequence, layout: dict = LAYOUT) -> np.ndarray:
    """Pixels of ``train.data.real_motion.project`` (placed by ``layout``) -> body heights, y down."""
    w, h = poses.size
    centre = np.array([layout["centre"][0] * w, layout["centre"][1] * h])
    return (poses.keypoints.astype(np.float64) - centre) / (layout["height"] * h)


def to_pixels(kp: np.ndarray, size: tuple[int, int], layout: dict = LAYOUT) -> np.ndarray:
    w, h = size
    centre = np.array([layout["centre"][0] * w, layout["centre"][1] * h])
    return (kp * layout["height"] * h + centre).astype(np.float32)


def build_pools(motions, cfg: MotionGraphConfig | None = None, project=None) -> dict[str, StylePool]:
    """Style -> the segments of its clips, every clip seen from each of ``cfg.views``.
    ``project(motion, yaw_deg)`` -> PoseSequence at FPS (default ``train.data.real_motion.project``)."""
    cfg = cfg or MotionGraphConfig()
    if project is None:
        from train.data.real_motion import project
    pools: dict[str, StylePool] = {}
    from train.evaluation.metrics import real_motion_stats

    for motion in motions:
        front = project(motion, 0.0)
        if real_motion_stats(front.keypoints, front.confidence)["wrists"] < cfg.min_wrist_speed:
            continue
        # one set of cuts for every view: the beats are the dancer's, not the camera's
        beats = dance_beats(front, FPS) * FPS - 0.5
        cuts = [beats[0]] if len(beats) else []
        for b in beats[1:]:
            if (b - cuts[-1]) / FPS >= cfg.min_segment_s:
                cuts.append(b)
        pool = pools.setdefault(motion.style, StylePool())
        for yaw in cfg.views:
            poses = front if yaw == 0.0 else project(motion, yaw)
            pool.clips.append(_Clip(f"{motion.name}@{yaw:g}", to_body_units(poses), poses.confidence))
            ci = len(pool.clips) - 1
            for a, b in zip(cuts[:-1], cuts[1:]):
                if (b - a) / FPS <= cfg.max_segment_s:
                    pool.clip.append(ci)
                    pool.start.append(float(a))
                    pool.stop.append(float(b))
    for pool in pools.values():
        _index(pool)
    return pools


def _index(pool: StylePool) -> None:
    S = len(pool.clip)
    clip, start, stop = np.asarray(pool.clip), np.asarray(pool.start), np.asarray(pool.stop)
    succ = np.full(S, -1)
    same = (clip[1:] == clip[:-1]) & (np.abs(start[1:] - stop[:-1]) < 1e-6)
    succ[:-1][same] = np.arange(1, S)[same]
    pool.successor = succ
    shape = (S, N_JOINTS, 2)
    pool.pose0, pool.pose1, pool.vel0, pool.vel1 = (np.zeros(shape) for _ in range(4))
    pool.dx, energy = np.zeros(S), np.zeros(S)
    speeds = [motion_speed(c.kp, FPS) for c in pool.clips]
    for s in range(S):
        c = pool.clips[clip[s]]
        for t, pose, vel in ((start[s], pool.pose0, pool.vel0), (stop[s], pool.pose1, pool.vel1)):
            p = _interp(c.kp, np.array([t, t + 1.0]))
            pose[s] = p[0] - p[0, HIP]
            vel[s] = (p[1] - p[0]) * FPS
        pool.dx[s] = (
            _interp(c.kp[:, HIP, 0], np.array([stop[s]]))[0] - _interp(c.kp[:, HIP, 0], np.array([start[s]]))[0]
        )
        energy[s] = speeds[clip[s]][int(start[s]) : int(np.ceil(stop[s])) + 1].mean()
    pool.energy_rank = np.argsort(np.argsort(energy)) / max(S - 1, 1)


def _fade(x):
    """1 at 0 easing to 0 at 1 (and after)."""
    return 0.5 + 0.5 * np.cos(np.pi * np.clip(x, 0, 1))


def beat_grid(features: np.ndarray, fps: float = FPS) -> np.ndarray:
    """Music beats as fractional frames, extended by the median period to cover the song."""
    T = len(features)
    beats = music_beats(features, fps) * fps - 0.5
    if len(beats) < 2:
        beats = np.arange(0.0, T, fps * 0.5)  # no beat found: dance at 120 BPM
    period = float(np.median(np.diff(beats)))
    before = beats[0] - period * np.arange(int(np.ceil((beats[0] + 1) / period)), 0, -1)
    after = beats[-1] + period * np.arange(1, int(np.ceil((T - beats[-1]) / period)) + 2)
    return np.concatenate([before, beats, after])


def _beat_energy(features: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """(len(grid) - 1,) rank (0..1) of each beat interval's loudness + onset strength."""
    f = np.asarray(features, np.float64)
    level = (f[:, RMS] - f[:, RMS].mean()) / (f[:, RMS].std() + 1e-9) + (f[:, ONSET] - f[:, ONSET].mean()) / (
        f[:, ONSET].std() + 1e-9
    )
    e = np.array(
        [
            level[max(0, int(a)) : max(int(a) + 1, int(b))].mean() if int(a) < len(f) else 0.0
            for a, b in zip(grid[:-1].clip(0), grid[1:].clip(0))
        ]
    )
    return np.argsort(np.argsort(e)) / max(len(e) - 1, 1)


def dance_to_music(
    pools: dict[str, StylePool],
    features: np.ndarray,
    style: str,
    seed: int = 0,
    size: tuple[int, int] = (256, 256),
    cfg: MotionGraphConfig | None = None,
    layout: dict = LAYOUT,
) -> PoseSequence:
    """A dance of ``style`` to the music whose (T, 36) features are given, from real clips."""
    cfg = cfg or MotionGraphConfig()
    if style not in pools:
        raise ValueError(f"no real motion of style {style!r}; known: {', '.join(sorted(pools))}")
    pool, rng = pools[style], np.random.default_rng(seed)
    lively = pool.energy_rank >= cfg.calm_share.get(style, 0.0)
    T = len(features)
    grid = beat_grid(features)
    music_rank = _beat_energy(features, grid)
    duration = pool.duration
    out = np.zeros((T, N_JOINTS, 2))
    conf = np.zeros((T, N_JOINTS), np.float32)
    recent: list[int] = []
    cur, root_x, last = -1, 0.0, None  # last: the output pose at the current seam (21, 2)
    last_vel = np.zeros((N_JOINTS, 2))
    j = 0
    picks = []
    while j < len(grid) - 1 and grid[j] < T:
        best = None
        for n in cfg.beats_per_segment:
            if j + n >= len(grid):
                continue
            span = (grid[j + n] - grid[j]) / FPS
            stretch = span / duration
            ok = (stretch >= cfg.min_stretch) & (stretch <= cfg.max_stretch) & lively
            if not ok.any():
                continue
            cost = cfg.stretch_weight * np.abs(np.log(stretch))
            cost += cfg.energy_weight * np.abs(pool.energy_rank - music_rank[min(j, len(music_rank) - 1)])
            if last is not None:
                seam = np.linalg.norm(pool.pose0 - (last - last[HIP]), axis=-1).mean(-1)
                vel = np.linalg.norm(pool.vel0 / stretch[:, None, None] - last_vel, axis=-1).mean(-1)
                cost += seam + cfg.velocity_weight * vel
                follows = np.zeros(len(cost), bool)
                if cur >= 0 and pool.successor[cur] >= 0:
                    follows[pool.successor[cur]] = True
                cost += np.where(follows, 0.0, cfg.jump_cost)
            wander = np.abs(root_x + pool.dx) - cfg.home_radius
            cost += cfg.home_weight * np.maximum(wander, 0.0)
            if recent:
                cost[recent] += cfg.repeat_weight
            cost = np.where(ok, cost, np.inf)
            if best is None or cost.min() < best[0].min():
                best = (cost, n, stretch)
        if best is None:  # no segment fits this beat (e.g. a tempo outside every clip's pace)
            j += 1
            continue
        cost, n, stretch = best
        p = np.exp(-(cost - cost.min()) / cfg.temperature)
        s = int(rng.choice(len(p), p=p / p.sum()))
        picks.append(s)
        recent = (recent + [s])[-cfg.repeat_window :]
        c = pool.clips[pool.clip[s]]
        f0, f1 = int(np.ceil(grid[j])), int(np.ceil(grid[j + n]))
        frames = np.arange(max(f0, 0), min(f1, T))
        u = (frames - grid[j]) / (grid[j + n] - grid[j])
        src = pool.start[s] + u * (pool.stop[s] - pool.start[s])
        raw = _interp(c.kp, src)
        start_pose = _interp(c.kp, np.array([pool.start[s]]))[0]
        raw[..., 0] += root_x - start_pose[HIP, 0]
        residual = np.zeros((N_JOINTS, 2))
        if last is not None:  # carry the seam's difference and let it fade
            start_pose_x = start_pose.copy()
            start_pose_x[:, 0] += root_x - start_pose[HIP, 0]
            residual = last - start_pose_x
            raw += residual[None] * _fade((frames - grid[j]) / cfg.blend_frames)[:, None, None]
        out[frames] = raw
        conf[frames] = _interp(c.cf, src)
        end_pose = _interp(c.kp, np.array([pool.stop[s], pool.stop[s] + 1.0]))
        root_x += end_pose[0, HIP, 0] - start_pose[HIP, 0]
        end_x = end_pose[0].copy()
        end_x[:, 0] += root_x - end_pose[0, HIP, 0]
        last = end_x + residual * _fade((grid[j + n] - grid[j]) / cfg.blend_frames)
        last_vel = (end_pose[1] - end_pose[0]) * FPS / stretch[s]
        cur, j = s, j + n
    filled = conf.any(1)
    if not filled.any():  # no segment fits any beat (a tempo outside every clip's pace): stand still
        c = pool.clips[pool.clip[0] if pool.clip else 0]
        t0 = np.array([pool.start[0] if pool.clip else 0.0])
        out[:] = _interp(c.kp, t0)[0] - [_interp(c.kp, t0)[0, HIP, 0], 0.0]
        conf[:] = _interp(c.cf, t0)[0]
    elif not filled.all():  # frames before the first / after the last segment hold the nearest pose
        idx = np.flatnonzero(filled)
        near = idx[np.abs(np.arange(T)[:, None] - idx[None]).argmin(1)]
        out, conf = out[near], conf[near]
    if cfg.lock_feet:
        out = lock_feet(out, contact_labels(out, FPS))
    meta = {
        "generator": "real-motion graph (train.corpus.motion_graph)",
        "seed": int(seed),
        "segments": [pool.clips[pool.clip[s]].name + f":{pool.start[s]:.0f}" for s in picks[:400]],
    }
    return PoseSequence(to_pixels(out, size, layout), conf, FPS, size, style, meta)
