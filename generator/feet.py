"""Feet that stand and step: which frames a foot bears weight, the foot step that holds such
a foot and lifts it into a step when the body has left it behind (``step_feet``,
``FootStepper``), the older foot lock (``plant_feet``), and the two-bone IK (in the image
plane) that bends the knee to reach a moved foot.

A 2D dance whose joints come from a regression (or from blending two clips) lets a standing
foot drift a little every frame; a viewer sees it skate and never step. The contact rule is
the one the real-motion judge uses (train.evaluation.metrics): a foot bears weight where its
lowest point is within ``ground_band`` body heights of the ground line and it moves up or
down by less than ``vertical_speed`` body heights a second.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d

from generator.contract import config_check
from generator.contract.config_check import Float, List
from generator.contract.skeleton import J

# (hip, knee, ankle, toe) of each foot, right first as in the contract's order
FEET = (
    (J["r_hip"], J["r_knee"], J["r_ankle"], J["r_big_toe"]),
    (J["l_hip"], J["l_knee"], J["l_ankle"], J["l_big_toe"]),
)


@dataclass
class ContactRule:
    ground_band: float = 0.05  # body heights above the ground line
    vertical_speed: float = 0.1  # body heights a second
    ground_percentile: float = 95.0  # the ground line: this percentile of the lowest foot point (y down)
    smooth_frames: float = 2.0
    min_frames: int = 3  # shorter contacts are noise, not a step
    ground_window_s: float | None = None  # the ground line over a centred window (None: the whole dance)


DEFAULT_FOOT_SLIDE = 0.05  # body heights/s, for a generator file that names no per-style slide
RELEASE_S = 0.3  # a held foot is back on its own path within a step's time
LIFT_FIRST = 0.2  # share of a step's time at each end spent rising or landing, not travelling
STEP_CONTACT = ContactRule(ground_window_s=2.0)  # the foot step finds the floor as the judge does
KICK_HEIGHT = 0.25  # body heights: a free foot this high keeps its height when the hover is set down


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of each run of True."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))


def ground_line(
    lowest: np.ndarray, fps: float, window_s: float | None, percentile: float = 95.0, pad: str = "reflect"
) -> np.ndarray:
    """(T,) y of the floor under a dance: ``percentile`` of ``lowest`` (T,), the lowest foot
    point's y (y down), over the whole dance (``window_s`` None) or over a centred window of
    ``window_s`` seconds, one percentile call over every window. ``pad``: how the ends are
    padded ("reflect": they see their own frames mirrored in; "edge" where the dance is no
    longer than half a window)."""
    lowest = np.asarray(lowest, np.float64)
    if window_s is None or len(lowest) < 2:
        return np.full(len(lowest), np.percentile(lowest, percentile))
    half = max(1, int(round(window_s * fps / 2)))
    padded = np.pad(lowest, half, mode=pad if pad != "reflect" or len(lowest) > half else "edge")
    return np.percentile(np.lib.stride_tricks.sliding_window_view(padded, 2 * half + 1), percentile, axis=1)


def foot_heights(kp: np.ndarray, fps: float, rule: ContactRule | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(T, 2) height of each foot's lowest point above the ground line (body heights; the
    ground as ``rule`` finds it) and (T, 2) its vertical speed (body heights/s), on the
    poses smoothed by ``rule.smooth_frames``. ``kp`` (T, 21, 2) in body heights, y down."""
    rule = rule or ContactRule()
    kp = gaussian_filter1d(np.asarray(kp, np.float64), rule.smooth_frames, axis=0, mode="nearest")
    lowest = np.stack([np.maximum(kp[:, a, 1], kp[:, t, 1]) for _, _, a, t in FEET], 1)  # (T, 2)
    low = lowest.max(1)
    # windowed as the judge finds it (train.evaluation.motion_judge.GROUND_WINDOW_S): a floor that drifts with the camera
    window = None if len(low) < 3 else rule.ground_window_s
    ground = ground_line(low, fps, window, rule.ground_percentile)[:, None]
    vy = np.abs(np.gradient(lowest, axis=0)) * fps if len(lowest) > 1 else np.zeros_like(lowest)
    return ground - lowest, vy


def contact_labels(kp: np.ndarray, fps: float, rule: ContactRule | None = None) -> np.ndarray:
    """(T, 2) bool: the right and left foot bear weight. ``kp`` (T, 21, 2) in body heights
    (``skeleton.normalize``'s units, y down)."""
    rule = rule or ContactRule()
    return _contacts(*foot_heights(kp, fps, rule), rule)


def _contacts(height: np.ndarray, vy: np.ndarray, rule: ContactRule) -> np.ndarray:
    """``contact_labels`` from ``foot_heights``' output."""
    out = (height < rule.ground_band) & (vy < rule.vertical_speed)
    for f in range(2):
        for a, b in _runs(out[:, f]):
            if b - a < rule.min_frames:
                out[a:b, f] = False
    return out


def _two_bone_knee(hip: np.ndarray, ankle: np.ndarray, l1: np.ndarray, l2: np.ndarray, bend: np.ndarray) -> np.ndarray:
    """Knee positions (N, 2) with |hip-knee| = l1 and |knee-ankle| = l2 on the ``bend`` side
    (+1 / -1, the sign of the original knee's cross product); a leg too short to reach is
    straightened toward the ankle."""
    d = ankle - hip
    dist = np.linalg.norm(d, axis=-1).clip(1e-9)
    dist_c = np.maximum(np.minimum(dist, (l1 + l2) * 0.9999), 1e-9)
    along = (l1**2 - l2**2 + dist_c**2) / (2 * dist_c)
    across = np.sqrt(np.maximum(l1**2 - along**2, 0.0))
    u = d / dist[:, None]
    n = np.stack([-u[:, 1], u[:, 0]], -1)
    return hip + u * along[:, None] + n * (across * bend)[:, None]


def move_ankle(out: np.ndarray, f: int, frames: np.ndarray, new_ankle: np.ndarray, keep_height: bool = False) -> None:
    """Put foot ``f``'s ankle at ``new_ankle`` (N, 2) in ``frames`` (in place): the toe moves
    with it, the knee is re-solved so that thigh and shin keep their lengths. A point the leg
    cannot reach is drawn in along the leg to the farthest point it reaches (a held foot the
    body has moved away from rises onto its toes rather than slide); with ``keep_height`` it
    keeps its height and comes in sideways instead (a foot set down on the floor)."""
    hip, knee, ankle, toe = FEET[f]
    h, k, an = out[frames, hip], out[frames, knee], out[frames, ankle]
    l1, l2 = np.linalg.norm(k - h, axis=-1), np.linalg.norm(an - k, axis=-1)
    cross = (k - h)[:, 0] * (an - h)[:, 1] - (k - h)[:, 1] * (an - h)[:, 0]
    bend = np.where(cross >= 0, -1.0, 1.0)
    new_ankle = np.array(new_ankle, np.float64)
    limit = (l1 + l2) * 0.999
    if keep_height:
        across = np.sqrt(np.maximum(limit**2 - (new_ankle[:, 1] - h[:, 1]) ** 2, 0.0))
        new_ankle[:, 0] = h[:, 0] + np.clip(new_ankle[:, 0] - h[:, 0], -across, across)
    reach = new_ankle - h
    dist = np.linalg.norm(reach, axis=-1)
    far = dist > limit
    new_ankle[far] = h[far] + reach[far] * (limit[far] / dist[far])[:, None]
    # nor can a leg fold its ankle closer to the hip than thigh and shin differ (a kick lifted
    # further by a step): such a point is pushed out along the same line
    least = np.abs(l1 - l2) * 1.001
    near = (dist < least) & (dist > 1e-9)
    new_ankle[near] = h[near] + reach[near] * (least[near] / dist[near])[:, None]
    out[frames, knee] = _two_bone_knee(h, new_ankle, l1, l2, bend)
    out[frames, toe] += new_ankle - an
    out[frames, ankle] = new_ankle


def lock_feet(
    kp: np.ndarray,
    contacts: np.ndarray,
    ease_frames: int = 3,
    axes: tuple[int, ...] = (0, 1),
    max_speed: float = 0.0,
    max_release: int | None = None,
) -> np.ndarray:
    """Hold each weight-bearing foot where its contact began (ankle and toe move together) and
    re-solve the knee so that thigh and shin keep their lengths.

    ``axes``: which coordinates are held; (0,) holds the foot from sliding along the floor and
    lets it rise and roll (heel lifts, a bent knee). ``max_speed``: how far (kp units a frame)
    a held foot may still slide each frame (0 = it stands; a waltz glides). When the contact ends, the foot returns to
    its own path over as many frames as it was held (at most ``max_release``, up to the next
    contact): no snap. A held foot the leg cannot reach is drawn in along the leg to the
    farthest point it reaches, so no bone stretches. ``kp`` (T, 21, 2) in any units; returns
    a new array."""
    out = np.asarray(kp, np.float64).copy()
    T = len(out)
    keep = np.zeros(2)
    keep[list(axes)] = 1.0
    for f, (hip, knee, ankle, toe) in enumerate(FEET):
        shift = np.zeros((T, 2))
        runs = _runs(contacts[:, f])
        for r, (a, b) in enumerate(runs):
            step = np.diff(out[a:b, ankle], axis=0)
            slid = np.concatenate([np.zeros((1, 2)), np.cumsum(np.clip(step, -max_speed, max_speed), 0)])
            shift[a:b] = (slid - (out[a:b, ankle] - out[a, ankle])) * keep
            ramp = min(ease_frames, (b - a) // 2)
            if ramp > 0:
                shift[a : a + ramp] *= np.linspace(0, 1, ramp + 1)[1:, None]
            nxt = runs[r + 1][0] if r + 1 < len(runs) else T
            n = min(b - a, nxt - b, max_release or T)
            if n > 0:  # release: the held offset fades out after the contact
                fade = 0.5 + 0.5 * np.cos(np.pi * np.arange(1, n + 1) / (n + 1))
                shift[b : b + n] = shift[b - 1] * fade[:, None]
        moved = np.flatnonzero(np.abs(shift).sum(1) > 0)
        if len(moved):
            move_ankle(out, f, moved, out[moved, ankle] + shift[moved])
    return out.astype(np.asarray(kp).dtype)


@dataclass
class FootStep:
    """How a dancer's feet move between holds (``step_feet``), per style in a generator file.

    ``stance_slide``: body heights a second a weight-bearing foot may still slide (its real
    dancers' slow standing feet, ``train.evaluation.calibrate``); ``lag``: body heights a held foot may
    trail its own path before it steps (fit so that the feet move as fast as the style's
    real dancers' do)."""

    stance_slide: float = 0.01
    lag: float = 0.05
    step_s: float = 0.2  # one step's time in the air
    lift: float = 0.07  # body heights at a step's top, plus lift_per_length x its length
    lift_per_length: float = 0.5
    max_lift: float = 0.12
    # A free foot's height h above the floor becomes KICK_HEIGHT * (h / KICK_HEIGHT) ** hover_power
    # (``settle_feet``): a regressed foot that hovers is set down, a kick stays a kick.
    hover_power: float = 1.0


# a generator file's "foot_step": one value a style for each field
config_check.register_table("foot_step", FootStep, List(Float(0.0, 10.0), 1, 1024))


class FootStepper:
    """Both feet as small machines that run forward over the frames (offline over a whole
    dance, live a few frames a tick, keeping their state between calls).

    Standing, a foot slides toward its own path by at most ``stance_slide``; once it trails by
    more than ``lag`` it steps: it rises on an arc and lands, ``step_s`` later, where its path
    is then (the frames after the ones given, when there are any, say where). A foot the
    model lifts itself (``airborne``) closes the gap while it is up; near the floor it stays
    where it is. One foot steps at a time unless the other trails twice as far."""

    def __init__(self, step: FootStep, fps: float):
        self.step = step
        self.k_step = max(2, int(round(step.step_s * fps)))
        self.slide = step.stance_slide / fps
        self.catch_up = 3.0 * step.lag / self.k_step
        self.pos: list[float] | None = None
        self.plan: list[list[tuple[float, float]]] = [[], []]  # (x, lift) of a step's frames still to come
        self.was_standing = [False, False]

    def advance(
        self, x: np.ndarray, contacts: np.ndarray, airborne: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The next ``n = len(contacts)`` frames: ``x`` (n + m, 2) sideways ankle positions of
        the model's feet for them and ``m`` frames after; ``contacts``, ``airborne`` (n, 2).
        Returns (n, 2) new ankle x, (n, 2) lifts (up = negative y), (n, 2) bool standing, and
        (n, 2) bool "a standing spell begins here"."""
        step, n = self.step, len(contacts)
        xs, cont, up = x.tolist(), contacts.tolist(), airborne.tolist()
        if self.pos is None:
            self.pos = [xs[0][0], xs[0][1]] if n else [0.0, 0.0]
        pos, plan = self.pos, self.plan
        new_x = [[0.0, 0.0] for _ in range(n)]
        lift = np.zeros((n, 2))
        standing = np.zeros((n, 2), bool)
        begins = np.zeros((n, 2), bool)
        for t in range(n):
            for f in (0, 1):
                if plan[f]:
                    new_x[t][f], lift[t, f] = plan[f].pop(0)
                    self.was_standing[f] = False
                    continue
                lag = xs[t][f] - pos[f]
                if not up[t][f]:
                    other_up = bool(plan[1 - f])
                    if abs(lag) > step.lag and t + 1 < len(xs) and (not other_up or abs(lag) > 2 * step.lag):
                        k = min(self.k_step, len(xs) - t)
                        target = xs[t + k - 1][f]
                        u = np.arange(1, k + 1) / k
                        # the foot leaves the floor before it travels and lands before it stops
                        ease = 0.5 - 0.5 * np.cos(np.pi * np.clip((u - LIFT_FIRST) / (1 - 2 * LIFT_FIRST), 0, 1))
                        height = min(step.lift + step.lift_per_length * abs(target - pos[f]), step.max_lift)
                        plan[f] = [
                            (pos[f] + (target - pos[f]) * e, -height * np.sin(np.pi * v)) for e, v in zip(ease, u)
                        ]
                        pos[f] = target
                        new_x[t][f], lift[t, f] = plan[f].pop(0)
                        self.was_standing[f] = False
                        continue
                    if cont[t][f]:
                        pos[f] += max(-self.slide, min(self.slide, lag))
                        standing[t, f] = True
                        begins[t, f] = not self.was_standing[f]
                else:
                    pos[f] += max(-self.catch_up, min(self.catch_up, lag))
                self.was_standing[f] = bool(standing[t, f])
                new_x[t][f] = pos[f]
        return np.asarray(new_x, np.float64).reshape(n, 2), lift, standing, begins


def step_feet(kp: np.ndarray, fps: float, step: FootStep, rule: ContactRule | None = None) -> np.ndarray:
    """The generator's foot step: rest the body on its lower foot (``ground_feet``), then make
    the feet stand and step as people's do. A regressed foot drifts along the floor all the
    time (a viewer sees it skate, and no step); here a weight-bearing foot holds (sliding no
    faster than ``step.stance_slide``) and, when the body has left it ``step.lag`` behind,
    lifts and steps to where the model's foot is (``FootStepper``). Rise and roll stay the
    model's; knees are re-solved, bones keep their lengths. ``kp`` (T, 21, 2) in body
    heights, y down; returns a new array."""
    out = ground_feet(kp, fps)
    if len(out) < 2:
        return out
    return apply_steps(out, 0, len(out), FootStepper(step, fps), fps, rule or STEP_CONTACT, [None, None])


def apply_steps(
    out: np.ndarray, start: int, stop: int, stepper: FootStepper, fps: float, rule: ContactRule, toe_hold: list
) -> np.ndarray:
    """Run ``stepper`` over frames [start, stop) of ``out`` (grounded poses; frames after
    ``stop`` are the look-ahead), moving ankles, knees and toes in place. A standing foot's
    toe keeps where it was against the ankle when the foot set down (``toe_hold``: that
    offset per foot, carried between calls)."""
    height, vy = foot_heights(out, fps, rule)
    if stepper.step.hover_power != 1.0:
        settle_feet(out, height, stepper.step.hover_power, start)
        height, vy = foot_heights(out, fps, rule)
    contacts = _contacts(height, vy, rule)[start:stop]
    airborne = (height > rule.ground_band)[start:stop]
    ankles = [a for _, _, a, _ in FEET]
    new_x, lift, standing, begins = stepper.advance(out[start:, ankles, 0], contacts, airborne)
    for f, (_, _, a, toe) in enumerate(FEET):
        frames = np.arange(start, stop)
        new = np.stack([new_x[:, f], out[start:stop, a, 1] + lift[:, f]], 1)
        moved = np.abs(new - out[start:stop, a]).sum(1) > 1e-9
        if moved.any():
            move_ankle(out, f, frames[moved], new[moved])
        for i in range(stop - start):  # a standing foot does not turn on the floor: the toe stays put too
            if begins[i, f] or (standing[i, f] and toe_hold[f] is None):
                toe_hold[f] = out[start + i, toe] - out[start + i, a]
            if standing[i, f]:
                out[start + i, toe] = out[start + i, a] + toe_hold[f]
            else:
                toe_hold[f] = None
    return out


def settle_feet(out: np.ndarray, height: np.ndarray, power: float, start: int = 0) -> None:
    """Set hovering feet down (in place, from frame ``start``; knees re-solved): a foot
    ``height`` (T, 2, ``foot_heights``) above the floor is lowered to KICK_HEIGHT x (height /
    KICK_HEIGHT) ** ``power``. A network that cannot tell when a foot is up draws both feet a
    little up most of the time (street dances: the free foot above 0.05 body heights in ~45 %
    of frames; real dancers ~11 %); the map keeps a kick's height and order."""
    h = np.clip(height[start:], 0.0, None)
    lower_feet(out, np.where(h < KICK_HEIGHT, h - KICK_HEIGHT * (h / KICK_HEIGHT) ** power, 0.0), start)


def lower_feet(out: np.ndarray, drop: np.ndarray, start: int = 0) -> None:
    """Lower each foot (in place) by ``drop`` ((T - start, 2), kp units) from frame ``start``:
    ankle and toe move down, the knee is re-solved, and where the leg cannot reach that far
    out at that height the foot comes in along the floor (``move_ankle(keep_height=True)``)."""
    for f, (_, _, ankle, _) in enumerate(FEET):
        frames = start + np.flatnonzero(drop[:, f] > 1e-9)
        if len(frames):
            down = np.stack([np.zeros(len(frames)), drop[frames - start, f]], 1)
            move_ankle(out, f, frames, out[frames, ankle] + down, keep_height=True)


def ground_feet(
    kp: np.ndarray, fps: float, window_s: float = 6.0, max_lift: float = 0.12, smooth_frames: float = 1.5
) -> np.ndarray:
    """Rest the body on its lower foot: each frame is moved up or down so that its lowest foot
    point sits on the ground line (this percentile of the lowest point over a ``window_s``
    window, as the judge finds it). A regressed dance bobs as a whole, both feet off the floor
    at once (real dancers keep a foot on it in ~90 % of frames); gaps above ``max_lift`` body
    heights are taken as jumps and keep what exceeds it. ``kp`` (T, 21, 2) in body heights,
    y down; returns a new array."""
    kp = np.asarray(kp, np.float64)
    T = len(kp)
    lowest = np.max([np.maximum(kp[:, a, 1], kp[:, t, 1]) for _, _, a, t in FEET], axis=0)  # (T,)
    gap = (
        ground_line(lowest, fps, window_s, ContactRule.ground_percentile) - lowest
    )  # > 0: the lower foot floats above the floor
    shift = np.where(gap > max_lift, max_lift, gap)
    shift = gaussian_filter1d(shift, smooth_frames, mode="nearest") if T > 1 else shift
    out = kp.copy()
    out[..., 1] += shift[:, None]
    return out


def plant_feet(kp: np.ndarray, fps: float, slide: float, rule: ContactRule | None = None) -> np.ndarray:
    """The foot lock (live dancing, and files without a foot step): rest the body on its lower
    foot (``ground_feet``), then hold every weight-bearing foot from sliding along the floor faster than ``slide`` body heights
    a second (measured from the style's real dancers by ``train.evaluation.motion_judge.foot_slide_by_style``),
    its rise and roll left free."""
    rule = rule or ContactRule()
    out = ground_feet(kp, fps)
    return lock_feet(
        out, contact_labels(out, fps, rule), axes=(0,), max_speed=slide / fps, max_release=int(round(RELEASE_S * fps))
    )
