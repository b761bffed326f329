"""Whole-body motion of generated dances against the rule choreographies of the same songs.

What a viewer sees first is whether the whole body dances: the hips travel and bounce,
the feet step, the limbs keep their length, the stops land on the beat. For one song and
one style this measures, for the generated dance and for the rule choreographer's dances
of the same music (several dancers):

- BAS over music beats and over dance beats (sigma 0.1 s), and the same for the dance
  shifted by half a beat (the control: an on-beat dance must lose when shifted);
- hip travel range (x) and bounce (y), hip speed, ankle speed, mean joint speed, each also as a
  ratio to the choreographies' mean;
- bone-length CV (median and worst bone).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from generator.contract.constants import FPS
from train.evaluation.metrics import beat_align_score, dance_beats, music_beats, normalized_keypoints, whole_body_motion

SIGMA = 0.1
RATIO_KEYS = ("hip_range_x", "hip_range_y", "hip_speed", "ankle_speed", "joint_speed")


def half_beat_shift(features: np.ndarray, kp: np.ndarray, fps: float = FPS) -> np.ndarray:
    mb = music_beats(features, fps)
    period = float(np.median(np.diff(mb))) if len(mb) > 1 else 0.5
    return np.roll(kp, int(round(period * fps / 2)), axis=0)


def beat_scores(features: np.ndarray, kp: np.ndarray, fps: float = FPS) -> dict:
    mb, db = music_beats(features, fps), dance_beats(kp, fps)
    shifted = dance_beats(half_beat_shift(features, kp, fps), fps)
    return {
        "bas_music": beat_align_score(mb, db, SIGMA, "music"),
        "bas_dance": beat_align_score(mb, db, SIGMA, "dance"),
        "ctl_music": beat_align_score(mb, shifted, SIGMA, "music"),
        "ctl_dance": beat_align_score(mb, shifted, SIGMA, "dance"),
    }


@dataclass
class MotionRow:
    song: str
    style: str
    who: str  # "generated" or "rule"
    bas_music: float
    bas_dance: float
    ctl_music: float
    ctl_dance: float
    hip_range_x: float
    hip_range_y: float
    hip_speed: float
    ankle_speed: float
    joint_speed: float
    bone_cv_median: float
    bone_cv_worst: float
    ratios: dict | None = None  # generated / rule mean, for RATIO_KEYS
    judged: str | None = None  # the independent judge's style

    def as_dict(self) -> dict:
        return asdict(self)


def motion_row(song: str, style: str, who: str, features: np.ndarray, kp: np.ndarray, fps: float = FPS) -> MotionRow:
    return MotionRow(song, style, who, **beat_scores(features, kp, fps), **whole_body_motion(kp, fps))


def song_rows(
    gen, features: np.ndarray, song: str, styles, seeds: int = 2, judge=None, fps: float = FPS
) -> list[MotionRow]:
    """Rows for one song: per style, the generated dance (seed 0) and the mean of ``seeds``
    rule choreographies; generated rows carry their ratios to the choreographies."""
    from train.data.synthetic.choreography import choreograph

    rows = []
    for style in styles:
        rule_kp = [choreograph(features, style, seed=s).keypoints for s in range(seeds)]
        rule = [motion_row(song, style, "rule", features, kp, fps) for kp in rule_kp]
        keys = [k for k in asdict(rule[0]) if isinstance(getattr(rule[0], k), float)]
        mean_rule = MotionRow(song, style, "rule", **{k: float(np.mean([getattr(r, k) for r in rule])) for k in keys})
        if judge is not None:  # the judge on the ground truth: how far its verdicts can be trusted
            mean_rule.judged = "/".join(judge(kp) for kp in rule_kp)
        kp = gen.generate(features, style=style, seed=0).keypoints
        row = motion_row(song, style, "generated", features, kp, fps)
        row.ratios = {k: getattr(row, k) / max(getattr(mean_rule, k), 1e-9) for k in RATIO_KEYS}
        if judge is not None:
            row.judged = judge(kp)
        rows += [row, mean_rule]
    return rows


def format_table(rows: list[MotionRow]) -> str:
    head = (
        "| song | style | who | BAS music (ctl) | BAS dance (ctl) | hip range x / y | hip speed | ankle speed "
        "| joint speed | bone CV med / worst | judged |"
    )
    lines = [head, "|" + "---|" * 11]
    for r in rows:
        ratio = (lambda k: f" ({r.ratios[k]:.2f}x)") if r.ratios else (lambda k: "")
        lines.append(
            f"| {r.song} | {r.style} | {r.who} | {r.bas_music:.2f} ({r.ctl_music:.2f}) | {r.bas_dance:.2f} "
            f"({r.ctl_dance:.2f}) | {r.hip_range_x:.3f}{ratio('hip_range_x')} / {r.hip_range_y:.3f}"
            f"{ratio('hip_range_y')} | {r.hip_speed:.3f}{ratio('hip_speed')} | {r.ankle_speed:.3f}"
            f"{ratio('ankle_speed')} | {r.joint_speed:.3f}{ratio('joint_speed')} | {r.bone_cv_median:.3f} / "
            f"{r.bone_cv_worst:.3f} | {r.judged or ''} |"
        )
    return "\n".join(lines)


def motion_plot(
    path, features: np.ndarray, kp: np.ndarray, rule_kp: np.ndarray, title: str, seconds: float = 12.0, fps: float = FPS
) -> None:
    """Speed of the hip and the wrists (body heights/s) of a generated and a rule dance over
    the first ``seconds``, with the music beats as vertical lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from generator.contract.skeleton import J

    n = int(seconds * fps)
    t = np.arange(n) / fps
    fig, axes = plt.subplots(2, 1, figsize=(10, 5), sharex=True)
    for ax, (name, poses) in zip(axes, (("generated", kp), ("rule choreographer", rule_kp))):
        x = normalized_keypoints(poses[:n])
        v = np.linalg.norm(np.gradient(x, axis=0), axis=-1) * fps
        ax.plot(t, v[:, J["mid_hip"]], label="mid hip")
        ax.plot(t, v[:, [J["r_wrist"], J["l_wrist"]]].mean(-1), label="wrists", alpha=0.8)
        ax.plot(t, v[:, [J["r_ankle"], J["l_ankle"]]].mean(-1), label="ankles", alpha=0.8)
        for b in music_beats(features[:n], fps):
            ax.axvline(b, color="grey", lw=0.5, alpha=0.6)
        ax.set_ylabel("heights / s")
        ax.set_title(f"{title}: {name}", fontsize=9)
        ax.legend(loc="upper right", fontsize=7)
    axes[-1].set_xlabel("seconds (grey: music beats)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


# --- the independent style judge ---------------------------------------------------------

JUDGE_WINDOW = 120  # frames of a style-statistics window (4 s)


def motion_statistics(kp: np.ndarray) -> np.ndarray:
    """(N, F) statistics of 4 s windows of a dance: per-joint speed and acceleration
    histograms (log bins) plus mean and spread of positions about the hip."""
    x = normalized_keypoints(kp)
    rows = []
    for s in range(0, len(x) - JUDGE_WINDOW + 1, JUDGE_WINDOW // 2):
        w = x[s : s + JUDGE_WINDOW]
        v = np.linalg.norm(np.diff(w, axis=0), axis=-1) * 30
        a = np.linalg.norm(np.diff(w, 2, axis=0), axis=-1) * 900
        bins_v, bins_a = np.geomspace(0.01, 10, 9), np.geomspace(0.3, 300, 9)
        hv = np.stack([np.histogram(v[:, j], bins_v)[0] for j in range(21)]) / len(v)
        ha = np.stack([np.histogram(a[:, j], bins_a)[0] for j in range(21)]) / len(a)
        rel = w - w[:, 8:9]
        rows.append(
            np.concatenate(
                [
                    hv.ravel(),
                    ha.ravel(),
                    rel.mean(0).ravel(),
                    rel.std(0).ravel(),
                    [v.mean(), a.mean(), np.percentile(v, 90)],
                ]
            )
        )
    return np.asarray(rows)


def balanced_sample(clips: list, max_dances: int) -> list:
    """At most ``max_dances`` clips, as many of each style, spread over the songs."""
    by_style: dict[str, list] = {}
    for c in clips:
        by_style.setdefault(c.style, []).append(c)
    per = max(1, max_dances // max(1, len(by_style)))
    return [c for group in by_style.values() for c in group[:: max(1, len(group) // per)][:per]]


def motion_classifier(clips):
    """Logistic regression on the motion statistics of 4 s windows of ground-truth dances."""
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    xs, ys = [], []
    for c in clips:
        st = motion_statistics(c.poses.keypoints)
        xs.append(st)
        ys += [c.style] * len(st)
    return make_pipeline(StandardScaler(), LogisticRegression(C=0.5, max_iter=2000)).fit(np.concatenate(xs), ys)


def fit_judge(data: str, max_dances: int = 120):
    """The independent style judge: logistic regression on motion statistics of ground-truth
    (rule) training dances only; returns kp -> majority style over 4 s windows. The dances are
    drawn evenly from each style (a plain stride over a set listed song by song, style by style,
    can miss a style altogether)."""
    from train.data.datasets import load_synthetic

    model = motion_classifier(balanced_sample(load_synthetic(data, "train"), max_dances))

    def judge(kp):
        votes = list(model.predict(motion_statistics(kp)))
        return max(set(votes), key=votes.count)

    return judge
