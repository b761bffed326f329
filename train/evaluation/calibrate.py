"""Calibrate a generator file's amplitude (``generator.amplitude``) to its teacher and its foot
step (``generator.feet.FootStep``) to real dancers, per style. The network's weights are not
touched; the numbers go into the file's metadata.

- ``amplitude``: the style's home pose (the circular mean bone angles of the network's dances)
  and, for each part (trunk, arms, legs), a gain of its slow swing and one of its quick motion,
  fit by bisection so that on training songs the part ranges as far (median spread) and moves
  as fast (median speed) as the training set's dances of the style on the same songs: the
  network's pull toward its mean pose and its quick small motion are undone, no further.

- ``stance_slide``: how fast a weight-bearing foot may still slide: the
  ``STANCE_PERCENTILE``th percentile of the contact sideways speeds of each of the style's
  real clips (seen from the front, the judge's contact rule), the median over its clips.
  Standing feet of real dancers barely move (street ~0.005 body heights/s, ballroom
  0.02-0.04); glides are what the steps carry.
- ``hover_power``: how far a hovering foot is set down (``generator.feet.settle_feet``), fit by
  bisection so that the dance's feet are as high above the floor (90th percentile over frames)
  as its style's real training clips' are: ballroom feet skim the floor (~0.02 body heights),
  street ones leave it (~0.05, modern ~0.1); where that is not enough, the steps' height
  (``lift``, ``lift_per_length``, ``max_lift``), no lower than ``lift_scale_range`` allows (a
  step that rises too slowly glides: the judge sees a skating foot).
- ``lag``: how far a standing foot trails the model's foot before it steps. It sets how often
  the feet step and so how fast they move; it is fit by bisection so that, on training songs,
  the feet move as fast for the speed of the hips as real dancers' do: median ankle speed =
  the dance's median hip speed x the real ankle-over-hip ratio of the dancers the style is
  judged against (``train.evaluation.motion_judge.reference_for``, training clips only: a ballroom
  dance's training sequences, a street style's real street figures). A ratio, not a speed:
  a dance's feet follow its body's energy, and two sequences of one dance differ in energy
  (the training cha-chas move their ankles 1.4x the held-out one's) more than in that ratio.

The dances are generated once without the foot step, and the step is re-run for each trial
lag: a calibration costs well under a minute.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np

from generator.amplitude import PART_JOINTS, PARTS, Amplitude, home_angles, widen
from generator.contract.constants import FPS
from generator.feet import FootStep, ground_feet, step_feet

STANCE_PERCENTILE = 25
# The legs' quick motion is the steps, and the body rides it: its speed is the foot step's to
# fit (its lag, to real dancers' ankle speed), so the amplitude only widens the legs' slow swing.
FOOT_STEP_PARTS = ("legs",)


@dataclass
class CalibrationConfig:
    songs: int = 6  # training songs the dances are generated on
    seconds: float = 30.0  # from each song's start
    seeds: tuple = (0, 1)  # dances per song and style (an odd seed is the mirror image)
    lag_range: tuple = (0.015, 0.25)  # body heights; the bisection stays inside
    hover_range: tuple = (1.0, 6.0)  # the foot step's hover_power
    # of the foot step's default step height: a step lower than ~0.5 of it rises too slowly for
    # the contact rule's vertical speed and glides (a skating foot, to the judge: 0.3 skated)
    lift_scale_range: tuple = (0.5, 2.0)
    slow_range: tuple = (1.0, 4.0)  # the amplitude's gain of the slow swing (see the module doc)
    fast_range: tuple = (0.5, 2.0)  # ... and of the quick motion
    # The trunk's slow gain at most this: part of a real dancer's trunk range is a turn (the
    # shoulders narrowing as they turn away), which a skeleton rigid in the image plane can only
    # show as a lean; tripled, a cha-cha leaned like a hiphop dancer (a ballroom dancer's
    # frame is upright: ``ballroom_trunk_slow_max``).
    trunk_slow_max: float = 3.0
    ballroom_trunk_slow_max: float = 2.0
    iterations: int = 12


def real_references(motions, fronts, styles) -> dict[str, dict]:
    """Style -> the mean figures (hip, wrists, ankles, spread) of the real dancers it is judged
    against, from training clips only (``motions`` should hold no held-out sequence; ``fronts``
    their front views)."""
    from train.evaluation.motion_judge import dance_stats, reference_for

    rows = [{"source": m.source, "style": m.style, "held_out": True, **dance_stats(p)} for m, p in zip(motions, fronts)]
    return {s: dict(reference_for(s, rows).mean) for s in styles}


def real_lifts(motions, fronts, styles) -> dict[str, float]:
    """Style -> the median ``lift`` figure (how high a free foot goes) of its own real training
    clips; a style the library lacks gets every clip's."""
    from train.evaluation.motion_judge import GROUND_WINDOW_S
    from train.evaluation.metrics import real_motion_stats

    by_style = {}
    for m, p in zip(motions, fronts):
        by_style.setdefault(m.style, []).append(real_motion_stats(p, fps=FPS, ground_window_s=GROUND_WINDOW_S)["lift"])
    every = float(np.median([v for vs in by_style.values() for v in vs])) if by_style else FootStep().lift
    return {s: float(np.median(by_style[s])) if s in by_style else every for s in styles}


def median_stat(dances: list[np.ndarray], key: str, fps: float = FPS) -> float:
    """Median over ``dances`` ((T, 21, 2) body heights) of one ``real_motion_stats`` figure,
    measured as the judge measures it."""
    from train.evaluation.metrics import real_motion_stats
    from train.evaluation.motion_judge import GROUND_WINDOW_S

    return float(np.median([real_motion_stats(d, fps=fps, ground_window_s=GROUND_WINDOW_S)[key] for d in dances]))


def _bisect(value, lo: float, hi: float, target: float, increasing: bool, iterations: int) -> tuple[float, float]:
    """(x, value(x)) nearest ``target`` for a monotone ``value`` on [lo, hi]."""
    best = None
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        v = value(mid)
        if best is None or abs(v - target) < abs(best[1] - target):
            best = (mid, v)
        if (v < target) == increasing:
            lo = mid
        else:
            hi = mid
    return best


def _fit_step(
    dances: list[np.ndarray],
    trial,
    key: str,
    target: float,
    bounds: tuple,
    increasing: bool,
    cfg,
    fps: float,
    log_scale: bool = True,
) -> tuple[float, float]:
    """(x, the figure it gives): the x within ``bounds`` whose dances, foot-stepped with
    ``trial(x)`` (a FootStep), have the median ``key`` figure nearest ``target``; bisected on
    a log scale (a length, a scale) or a linear one (a power)."""
    to_x, to_u = (math.exp, math.log) if log_scale else (float, float)
    value = lambda u: median_stat([step_feet(d, fps, trial(to_x(u))) for d in dances], key, fps)  # noqa: E731
    u, got = _bisect(value, *(to_u(v) for v in bounds), target, increasing, cfg.iterations)
    return to_x(u), got


def fit_lag(
    dances: list[np.ndarray],
    step: FootStep,
    target_ankles: float,
    config: CalibrationConfig | None = None,
    fps: float = FPS,
) -> tuple[float, float]:
    """(lag, the median ankle speed it gives) nearest ``target_ankles``, ``step``'s other fields
    kept (a shorter lag steps more often: the speed falls as the lag grows)."""
    cfg = config or CalibrationConfig()
    trial = lambda lag: replace(step, lag=lag)  # noqa: E731
    lag, got = _fit_step(dances, trial, "ankles", target_ankles, cfg.lag_range, False, cfg, fps)
    return round(lag, 4), got


def lifted(step: FootStep, scale: float) -> FootStep:
    """``step`` with its steps' height (``lift``, ``lift_per_length``, ``max_lift``) scaled
    from the defaults by ``scale``."""
    top = FootStep()
    return replace(
        step,
        lift=round(top.lift * scale, 4),
        lift_per_length=round(top.lift_per_length * scale, 4),
        max_lift=round(top.max_lift * scale, 4),
    )


def fit_hover(
    dances: list[np.ndarray],
    step: FootStep,
    target_lift: float,
    config: CalibrationConfig | None = None,
    fps: float = FPS,
) -> tuple[FootStep, float]:
    """(``step`` with the ``hover_power`` whose dances' median ``lift`` figure is nearest
    ``target_lift``, that figure): how far a hovering foot is set down. Power 1 if the dance's
    feet are no higher than that already."""
    cfg = config or CalibrationConfig()
    trial = lambda p: replace(step, hover_power=p)  # noqa: E731
    lo = cfg.hover_range[0]
    as_they_are = median_stat([step_feet(d, fps, trial(lo)) for d in dances], "lift", fps)
    if as_they_are <= target_lift:
        return trial(lo), as_they_are
    power, got = _fit_step(dances, trial, "lift", target_lift, cfg.hover_range, False, cfg, fps, log_scale=False)
    return trial(round(power, 3)), got


def fit_lift(
    dances: list[np.ndarray],
    step: FootStep,
    target_lift: float,
    config: CalibrationConfig | None = None,
    fps: float = FPS,
) -> tuple[FootStep, float]:
    """(``step`` with the steps' height whose dances' median ``lift`` figure is nearest
    ``target_lift``, that figure): a waltz glides, a street dancer's free foot leaves the floor."""
    cfg = config or CalibrationConfig()
    trial = lambda scale: lifted(step, scale)  # noqa: E731
    scale, got = _fit_step(dances, trial, "lift", target_lift, cfg.lift_scale_range, True, cfg, fps)
    return trial(scale), got


def part_motion(dances: list[np.ndarray], part: str) -> tuple[float, float]:
    """(spread, speed): medians over ``dances`` of how far and how fast a part's joints move
    (``joint_motion``, mean over the part's joints)."""
    from train.evaluation.metrics import joint_motion

    joints = list(PART_JOINTS[part])
    rows = [[np.nanmean(m["spread"][joints]), np.nanmean(m["speed"][joints])] for m in map(joint_motion, dances)]
    spread, speed = np.median(np.asarray(rows), 0)
    return float(spread), float(speed)


def fit_amplitude(
    dances: list[np.ndarray], taught: list[np.ndarray], config: CalibrationConfig | None = None, fps: float = FPS
) -> tuple[Amplitude, dict]:
    """(the amplitude whose widened ``dances`` swing as far as ``taught`` and move as fast,
    part by part; for each part its figures and the taught ones). Per part the slow gain is fit
    to the spread and the quick gain to the speed, in turn (each moves the other's figure a
    little): slow, quick, slow; the legs' slow gain only (``FOOT_STEP_PARTS``). The trunk
    first, since arms and legs ride on it."""
    cfg = config or CalibrationConfig()
    amp = Amplitude(home=home_angles(dances))
    report = {}
    for i, part in enumerate(PARTS):
        spread_t, speed_t = part_motion(taught, part)

        def motion(band, g, i=i, part=part):
            gains = {"slow": amp.slow.copy(), "fast": amp.fast.copy()}
            gains[band][i] = g
            trial = Amplitude(gains["slow"], gains["fast"], amp.home)
            return part_motion([ground_feet(widen(d, trial, fps), fps) for d in dances], part)

        slow_range = (
            (cfg.slow_range[0], min(cfg.slow_range[1], cfg.trunk_slow_max)) if part == "trunk" else cfg.slow_range
        )
        fits = [("slow", 0, spread_t, slow_range)]
        if part not in FOOT_STEP_PARTS:
            fits += [("fast", 1, speed_t, cfg.fast_range), ("slow", 0, spread_t, slow_range)]
        for band, k, target, (lo, hi) in fits:
            value = lambda g, band=band, k=k: motion(band, g)[k]  # noqa: E731
            gain = lo if value(lo) >= target else _bisect(value, lo, hi, target, True, cfg.iterations)[0]
            getattr(amp, band)[i] = round(gain, 3)
        spread, speed = motion("slow", amp.slow[i])
        report[part] = {
            "slow": float(amp.slow[i]),
            "fast": float(amp.fast[i]),
            "spread": round(spread, 4),
            "teacher_spread": round(spread_t, 4),
            "speed": round(speed, 4),
            "teacher_speed": round(speed_t, 4),
        }
    return amp, report


def calibrate(
    gen,
    features: list[np.ndarray],
    motions,
    config: CalibrationConfig | None = None,
    log=lambda msg: None,
    teacher: dict[str, list[np.ndarray]] | None = None,
) -> tuple[dict, dict]:
    """(metadata for the generator file: ``foot_step``, FootStep field -> one value per
    ``gen.styles``, and with ``teacher`` ``amplitude``, a gain and a home pose per style; a
    report per style). ``gen``: a ``DanceGenerator``; ``features``: (T, 36) features of
    training songs; ``motions``: the real training clips; ``teacher``: style -> the training
    set's dances of it on those songs ((T, 21, 2); a style without any keeps gain 1)."""
    cfg = config or CalibrationConfig()
    from train.data.real_motion import project
    from train.evaluation.motion_judge import BALLROOM_STYLES, foot_slide_by_style

    fronts = [project(m, 0.0, FPS) for m in motions]
    slides = foot_slide_by_style(motions, FPS, STANCE_PERCENTILE, fronts)  # the slow end of standing-foot slide
    refs = real_references(motions, fronts, gen.styles)
    lifts = real_lifts(motions, fronts, gen.styles)
    n = int(cfg.seconds * FPS)
    pin, gen.pin_feet = gen.pin_feet, False
    amplitude, gen.amplitude = gen.amplitude, None  # the network's own dances
    try:
        meta = {"foot_step": {k: [] for k in asdict(FootStep())}}
        if teacher is not None:
            meta["amplitude"] = {"slow": [], "fast": [], "home": []}
        report = {}
        for style in gen.styles:
            c_s, _ = gen._resolve(style)
            raw = [gen.generate_normalized(gen._features(f[:n]), c_s, seed)[0] for f in features for seed in cfg.seeds]
            widening = {}
            if teacher is not None:
                taught = [np.asarray(d)[:n] for d in teacher.get(style, [])]
                upright = replace(cfg, trunk_slow_max=cfg.ballroom_trunk_slow_max) if style in BALLROOM_STYLES else cfg
                amp, widening = (
                    fit_amplitude(raw, taught, upright) if taught else (Amplitude(home=home_angles(raw)), {})
                )
                meta["amplitude"]["slow"].append(amp.slow.tolist())
                meta["amplitude"]["fast"].append(amp.fast.tolist())
                meta["amplitude"]["home"].append([round(float(a), 5) for a in amp.home])
                raw = [widen(d, amp, FPS) for d in raw]
                log(
                    f"{style}: "
                    + ", ".join(
                        f"{p} x{w['slow']:.2f}/x{w['fast']:.2f} -> spread {w['spread']:.3f} ({w['teacher_spread']:.3f}) "
                        f"speed {w['speed']:.3f} ({w['teacher_speed']:.3f})"
                        for p, w in widening.items()
                    )
                )
            step = FootStep(slides.get(style, FootStep.stance_slide))
            hip = median_stat([ground_feet(d, FPS) for d in raw], "hip")
            ratio = refs[style]["ankles"] / refs[style]["hip"]
            # the lag sets how often the feet step, the hover power how low they hover: each moves both figures
            step.lag = fit_lag(raw, step, hip * ratio, cfg)[0]
            step, lift = fit_hover(raw, step, lifts[style], cfg)  # the hovering feet down first,
            if lift > 1.1 * lifts[style]:  # then lower steps if that is not enough
                step, lift = fit_lift(raw, step, lifts[style], cfg)
            step.lag, ankles = fit_lag(raw, step, hip * ratio, cfg)
            for k, v in asdict(step).items():
                meta["foot_step"][k].append(v)
            report[style] = {
                "amplitude": widening,
                "stance_slide": step.stance_slide,
                "lag": step.lag,
                "hover_power": step.hover_power,
                "lift": step.lift,
                "hip": round(hip, 4),
                "real_ankle_to_hip": round(ratio, 3),
                "ankles": round(ankles, 4),
                "foot_lift": round(lift, 4),
                "real_foot_lift": round(lifts[style], 4),
            }
            log(
                f"{style}: stance slide {step.stance_slide:.4f}, lag {step.lag:.4f} -> ankles {ankles:.3f} "
                f"(hip {hip:.3f} x real ankle/hip {ratio:.2f}); hover power {step.hover_power:.2f}, step lift "
                f"{step.lift:.3f} -> feet "
                f"{lift:.3f} above the floor at the 90th percentile (real {lifts[style]:.3f})"
            )
    finally:
        gen.pin_feet, gen.amplitude = pin, amplitude
    return meta, report
