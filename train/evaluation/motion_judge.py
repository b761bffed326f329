"""A judge against real dancers: how a dance moves beside real human motion.

Every dance, real or generated, is measured by ``train.evaluation.metrics.real_motion_stats`` (the units
of ``../shared/hooks/motion-check``: body heights, seconds, sigma 2 frames smoothing) and,
where it has music, by its BAS over music beats and the half-beat-shifted control
(``train.evaluation.motion_report.beat_scores``). The references:

- a ballroom style (cha-cha, rumba, waltz): the held-out ballroom sequences of that dance
  (median over sequences), danced to their own music;
- any other style: the "real street" figures of motion-check (``REAL_STREET`` ranges,
  ``REAL_STREET_MEAN``), with skating judged against the real clips of that style where the
  library has some, else against every street clip (AIST++ and G1).

The rules (``judge``):

- ballroom styles: hip, wrist and ankle speed and spread each within ``BALLROOM_BAND`` (0.7-1.3x)
  of the held-out real dancers;
- other styles: each of the four at least ``STREET_MIN_RATIO`` (0.5x) of the real mean and
  inside the real range;
- every dance with music: BAS >= control + ``BAS_MARGIN`` (0.1);
- all: skating no more than the real dancers' of the same kind; bone-length CV median
  <= ``BONE_CV_MEDIAN_MAX`` (0.02) and worst <= ``BONE_CV_WORST_MAX`` (0.08). (Real dancers
  projected to 2D do not meet the bone rule: foreshortening alone gives them CVs of 0.2-0.3.
  The rule is for generated dances, whose skeleton is rigid in the image plane.)
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from generator.contract.constants import FPS
from train.evaluation.metrics import real_motion_stats

STAT_KEYS = (
    "hip",
    "wrists",
    "ankles",
    "spread",
    "reach",
    "skating",
    "contact_fraction",
    "lift",
    "bone_cv_median",
    "bone_cv_worst",
)
BEAT_KEYS = ("bas", "ctl")
RATIO_KEYS = ("hip", "wrists", "ankles", "spread")
BALLROOM_STYLES = ("cha-cha", "rumba", "waltz")
STREET_SOURCES = ("aistpp", "g1")

# motion-check's figures for real dancers on their own songs (body heights, per second)
REAL_STREET = {"hip": (0.18, 0.41), "wrists": (0.59, 1.10), "ankles": (0.11, 0.67), "spread": (0.070, 0.111)}
REAL_STREET_MEAN = {"hip": 0.27, "wrists": 0.80, "ankles": 0.30, "spread": 0.085}

BALLROOM_BAND = (0.7, 1.3)
STREET_MIN_RATIO = 0.5
BAS_MARGIN = 0.1
BONE_CV_MEDIAN_MAX = 0.02
BONE_CV_WORST_MAX = 0.08
# The ground line of the contact rule: a centred window of this many seconds. The ballroom
# mocap's floor drifts by ~0.1 body heights over a clip in the image (a whole-clip ground
# finds a foot down in 9 % of a cha-cha's frames, a 2 s one in 73 %); a flat floor loses nothing.
GROUND_WINDOW_S = 2.0


FOOT_SLIDE_PERCENTILE = 90


def foot_slide_by_style(
    motions, fps: float = FPS, percentile: float = FOOT_SLIDE_PERCENTILE, fronts=None
) -> dict[str, float]:
    """Style -> how fast its real dancers' weight-bearing feet slide sideways at most (body
    heights a second: the ``percentile``th percentile of a clip's contact frames, seen from
    the front; the median over the style's clips). The foot lock lets a standing foot slide
    this fast and no faster: a waltz glides, a street dancer plants. ``fronts``: the clips'
    front views when already projected (one a motion)."""
    from train.evaluation.metrics import contact_sideways_speeds
    from train.data.real_motion import project

    per: dict[str, list[float]] = {}
    for k, m in enumerate(motions):
        poses = project(m, 0.0, fps) if fronts is None else fronts[k]
        v = contact_sideways_speeds(poses.keypoints, poses.confidence, fps, ground_window_s=GROUND_WINDOW_S)
        if len(v):
            per.setdefault(m.style, []).append(float(np.percentile(v, percentile)))
    return {s: round(float(np.median(v)), 4) for s, v in sorted(per.items())}


def dance_stats(poses, features: np.ndarray | None = None, fps: float = FPS) -> dict:
    """``real_motion_stats`` (windowed ground line) plus, with music ``features`` of the same
    frames, ``bas`` (BAS over music beats) and ``ctl`` (the same for the dance shifted by half
    a beat); NaN without music."""
    from generator.contract.poses import PoseSequence

    kp, cf = (poses.keypoints, poses.confidence) if isinstance(poses, PoseSequence) else (poses, None)
    out = real_motion_stats(kp, cf, fps, ground_window_s=GROUND_WINDOW_S)
    out["bas"] = out["ctl"] = float("nan")
    if features is not None:
        from train.evaluation.motion_report import beat_scores

        n = min(len(features), len(kp))
        b = beat_scores(np.asarray(features)[:n], np.asarray(kp)[:n], fps)
        out["bas"], out["ctl"] = b["bas_music"], b["ctl_music"]
    return out


def aggregate(rows: list[dict], keys=STAT_KEYS + BEAT_KEYS) -> dict:
    """Median over rows of each key, NaNs left out (NaN where every row is NaN); ``n`` rows."""
    out = {"n": len(rows)}
    for k in keys:
        v = np.array([r.get(k, np.nan) for r in rows], np.float64)
        v = v[np.isfinite(v)]
        out[k] = float(np.median(v)) if len(v) else float("nan")
    return out


@dataclass
class RealReference:
    """What a style is judged against: ``kind`` "ballroom" or "street"; ``mean`` the figures
    ratios are taken to; ``range`` (street) the real (low, high) per key; ``skating`` the real
    dancers' of the same kind."""

    kind: str
    name: str
    mean: dict
    skating: float
    range: dict | None = None
    n: int = 0


def is_ballroom(style: str) -> bool:
    return style in BALLROOM_STYLES


def ballroom_reference(style: str, held_out: list[dict]) -> RealReference:
    """The held-out ballroom sequences of one dance (their stats rows), median over them."""
    agg = aggregate(held_out)
    return RealReference(
        "ballroom", f"held-out {style}", {k: agg[k] for k in RATIO_KEYS}, agg["skating"], None, agg["n"]
    )


def street_reference(same_kind: list[dict], name: str = "real street") -> RealReference:
    """motion-check's real street figures; skating from ``same_kind`` (real clips' stats)."""
    agg = aggregate(same_kind)
    return RealReference("street", name, dict(REAL_STREET_MEAN), agg["skating"], dict(REAL_STREET), agg["n"])


def reference_for(style: str, real: list[dict]) -> RealReference:
    """The reference of ``style`` from real clips' rows (each with ``source``, ``style`` and
    ``held_out`` besides the stats): see the module doc."""
    if is_ballroom(style):
        return ballroom_reference(
            style, [r for r in real if r["source"] == "ballroom" and r["style"] == style and r.get("held_out", True)]
        )
    same = [r for r in real if r["source"] != "ballroom" and r["style"] == style]
    if same:
        return street_reference(same, f"real street (skating: {style})")
    return street_reference([r for r in real if r["source"] in STREET_SOURCES], "real street")


def ratios(stats: dict, ref: RealReference) -> dict:
    return {
        k: stats[k] / ref.mean[k] if ref.mean.get(k) and math.isfinite(ref.mean[k]) else float("nan")
        for k in RATIO_KEYS
    }


@dataclass
class Verdict:
    passed: bool
    checks: list = field(default_factory=list)  # (name, ok, detail)

    @property
    def failed(self) -> list[str]:
        return [name for name, ok, _ in self.checks if not ok]

    def summary(self) -> str:
        return "PASS" if self.passed else "FAIL: " + ", ".join(self.failed)

    def as_dict(self) -> dict:
        return {"passed": self.passed, "checks": [{"name": n, "ok": ok, "detail": d} for n, ok, d in self.checks]}


def judge(stats: dict, ref: RealReference) -> Verdict:
    """The pass/fail rules of the module doc for one dance's (or one style's median) stats.
    A measure that is NaN fails its rule, except BAS without music (not judged) and a
    reference skating that is NaN (no real foot ever bore weight: not judged)."""
    checks = []
    q = ratios(stats, ref)
    for k in RATIO_KEYS:
        v, r = stats[k], q[k]
        if ref.kind == "ballroom":
            lo, hi = BALLROOM_BAND
            checks.append((k, bool(lo <= r <= hi), f"{r:.2f}x of {ref.mean[k]:.3f} (band {lo}-{hi}x)"))
        else:
            lo, hi = ref.range[k]
            ok = bool(r >= STREET_MIN_RATIO and lo <= v <= hi)
            checks.append((k, ok, f"{v:.3f} = {r:.2f}x of {ref.mean[k]:.3f} (>= {STREET_MIN_RATIO}x, range {lo}-{hi})"))
    if math.isfinite(stats.get("bas", float("nan"))):  # every dance with music keeps its beat
        bas, ctl = stats["bas"], stats.get("ctl", float("nan"))
        checks.append(("beat", bool(bas >= ctl + BAS_MARGIN), f"BAS {bas:.2f} vs control {ctl:.2f} + {BAS_MARGIN}"))
    if math.isfinite(ref.skating):
        s = stats["skating"]
        checks.append(("skating", bool(s <= ref.skating + 1e-12), f"{s:.2f} vs real {ref.skating:.2f}"))
    med, worst = stats["bone_cv_median"], stats["bone_cv_worst"]
    checks.append(
        (
            "bone_cv",
            bool(med <= BONE_CV_MEDIAN_MAX and worst <= BONE_CV_WORST_MAX),
            f"median {med:.3f} (<= {BONE_CV_MEDIAN_MAX}), worst {worst:.3f} (<= {BONE_CV_WORST_MAX})",
        )
    )
    return Verdict(all(ok for _, ok, _ in checks), checks)


def judge_style(style: str, items: list[dict], ref: RealReference) -> dict:
    """A style's verdict: the rules on the median over its generated items, and how many of
    the items pass one by one."""
    agg = aggregate(items)
    v = judge(agg, ref)
    each = [judge(r, r["reference"] if isinstance(r.get("reference"), RealReference) else ref).passed for r in items]
    return {
        "style": style,
        "reference": ref.name,
        "n": len(items),
        "items_passed": int(sum(each)),
        "verdict": v,
        "median": agg,
    }


# --- tables --------------------------------------------------------------------------------


def _f(x, w=7, p=3) -> str:
    return f"{'-':>{w}}" if x is None or not math.isfinite(x) else f"{x:>{w}.{p}f}"


_STAT_HEAD = (
    f"{'hip':>7}{'wrists':>7}{'ankles':>7}{'spread':>7}{'reach':>7}{'skate':>7}{'contact':>8}"
    f"{'boneCV':>7}{'BAS':>6}{'ctl':>6}"
)


def _stat_cells(s: dict) -> str:
    return (
        _f(s["hip"])
        + _f(s["wrists"])
        + _f(s["ankles"])
        + _f(s["spread"])
        + _f(s["reach"])
        + _f(s["skating"], 7, 2)
        + _f(s["contact_fraction"], 8, 2)
        + _f(s["bone_cv_median"])
        + _f(s["bas"], 6, 2)
        + _f(s["ctl"], 6, 2)
    )


def real_table(groups: list[tuple[str, dict]]) -> str:
    """One row per real (source, style) group: medians over its clips."""
    lines = [f"{'real group':<26}{'n':>3}" + _STAT_HEAD]
    for name, agg in groups:
        lines.append(f"{name:<26}{agg['n']:>3}" + _stat_cells(agg))
    return "\n".join(lines)


def generated_table(rows: list[dict]) -> str:
    """One row per generated dance: its stats, its ratios to its reference, its verdict."""
    lines = [f"{'style':<9}{'music':<24}" + _STAT_HEAD + f"{'x hip':>7}{'x wr':>6}{'x an':>6}{'x sp':>6}  verdict"]
    for r in rows:
        q = r["ratios"]
        lines.append(
            f"{r['style']:<9}{r['music'][:23]:<24}"
            + _stat_cells(r)
            + _f(q["hip"], 7, 2)
            + _f(q["wrists"], 6, 2)
            + _f(q["ankles"], 6, 2)
            + _f(q["spread"], 6, 2)
            + "  "
            + r["verdict"].summary()
        )
    return "\n".join(lines)


def summary_table(results: list[dict]) -> str:
    lines = [f"{'style':<9}{'reference':<34}{'items':>6}{'pass':>6}  verdict on the median"]
    for s in results:
        lines.append(
            f"{s['style']:<9}{s['reference'][:33]:<34}{s['n']:>6}{s['items_passed']:>6}  {s['verdict'].summary()}"
        )
        for name, ok, detail in s["verdict"].checks:
            lines.append(f"{'':<15}{'ok ' if ok else 'NO '} {name:<8} {detail}")
    return "\n".join(lines)


def jsonable(x):
    """Plain JSON values: NaN -> None, dataclasses -> dicts."""
    if isinstance(x, Verdict):
        return x.as_dict()
    if isinstance(x, RealReference):
        return jsonable(asdict(x))
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x
