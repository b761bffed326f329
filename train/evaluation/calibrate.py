"""Calibrate a generator file's foot step (``generator.feet.FootStep``) to real dancers, per
style. The network's weights are not touched; the numbers go into the file's metadata.

- ``stance_slide``: how fast a weight-bearing foot may still slide: the
  ``STANCE_PERCENTILE``th percentile of the contact sideways speeds of each of the style's
  real clips (seen from the front, the judge's contact rule), the median over its clips.
  Standing feet of real dancers barely move (street ~0.005 body heights/s, ballroom
  0.02-0.04); glides are what the steps carry.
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
from dataclasses import asdict, dataclass

import numpy as np

from generator.contract.constants import FPS
from generator.feet import FootStep, ground_feet, step_feet

STANCE_PERCENTILE = 25


@dataclass
class CalibrationConfig:
    songs: int = 6  # training songs the dances are generated on
    seconds: float = 30.0  # from each song's start
    seeds: tuple = (0, 1)  # dances per song and style (an odd seed is the mirror image)
    lag_range: tuple = (0.015, 0.25)  # body heights; the bisection stays inside
    iterations: int = 12


def real_references(motions, fronts, styles) -> dict[str, dict]:
    """Style -> the mean figures (hip, wrists, ankles, spread) of the real dancers it is judged
    against, from training clips only (``motions`` should hold no held-out sequence; ``fronts``
    their front views)."""
    from train.evaluation.motion_judge import dance_stats, reference_for

    rows = [{"source": m.source, "style": m.style, "held_out": True, **dance_stats(p)} for m, p in zip(motions, fronts)]
    return {s: dict(reference_for(s, rows).mean) for s in styles}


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


def fit_lag(
    dances: list[np.ndarray],
    stance_slide: float,
    target_ankles: float,
    config: CalibrationConfig | None = None,
    fps: float = FPS,
) -> tuple[float, float]:
    """(lag, the median ankle speed it gives) nearest ``target_ankles`` (a shorter lag steps
    more often: the speed falls as the lag grows)."""
    cfg = config or CalibrationConfig()
    speed = lambda log_lag: median_stat(
        [
            step_feet(d, fps, FootStep(stance_slide, math.exp(log_lag)))  # noqa: E731
            for d in dances
        ],
        "ankles",
        fps,
    )
    log_lag, got = _bisect(speed, *(math.log(v) for v in cfg.lag_range), target_ankles, False, cfg.iterations)
    return round(math.exp(log_lag), 4), got


def calibrate(
    gen, features: list[np.ndarray], motions, config: CalibrationConfig | None = None, log=lambda msg: None
) -> tuple[dict, dict]:
    """(metadata for the generator file: ``foot_step``, FootStep field -> one value per
    ``gen.styles``; a report per style). ``gen``: a ``DanceGenerator``; ``features``: (T, 36)
    features of training songs; ``motions``: the real training clips."""
    cfg = config or CalibrationConfig()
    from train.data.real_motion import project
    from train.evaluation.motion_judge import foot_slide_by_style

    fronts = [project(m, 0.0, FPS) for m in motions]
    slides = foot_slide_by_style(motions, FPS, STANCE_PERCENTILE, fronts)  # the slow end of standing-foot slide
    refs = real_references(motions, fronts, gen.styles)
    n = int(cfg.seconds * FPS)
    pin, gen.pin_feet = gen.pin_feet, False
    try:
        meta = {"foot_step": {k: [] for k in asdict(FootStep())}}
        report = {}
        for style in gen.styles:
            c_s, _ = gen._resolve(style)
            raw = [gen.generate_normalized(gen._features(f[:n]), c_s, seed)[0] for f in features for seed in cfg.seeds]
            slide = slides.get(style, FootStep.stance_slide)
            hip = median_stat([ground_feet(d, FPS) for d in raw], "hip")
            ratio = refs[style]["ankles"] / refs[style]["hip"]
            lag, ankles = fit_lag(raw, slide, hip * ratio, cfg)
            for k, v in asdict(FootStep(slide, lag)).items():
                meta["foot_step"][k].append(v)
            report[style] = {
                "stance_slide": slide,
                "lag": lag,
                "hip": round(hip, 4),
                "real_ankle_to_hip": round(ratio, 3),
                "ankles": round(ankles, 4),
            }
            log(
                f"{style}: stance slide {slide:.4f}, lag {lag:.4f} -> ankles {ankles:.3f} "
                f"(hip {hip:.3f} x real ankle/hip {ratio:.2f})"
            )
    finally:
        gen.pin_feet = pin
    return meta, report
