"""Global pose normalization (Everybody Dance Now, Chan et al. 2019, sec. 3.3).

A source dancer's poses are moved into the target dancer's frame: each frame gets a scale
and a vertical translation interpolated, by where the source's ankles stand between her
nearest and farthest ankle positions, between the target's matching near and far values.
So a far-away tall source lands on the target's far ankle line at the target's far height,
and a near source on the target's near line and height. Horizontal motion is kept relative
to each dancer's median position, scaled the same way.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from generator.contract import config_check
from generator.contract.poses import PoseSequence
from generator.contract.skeleton import J

ANKLES = (J["r_ankle"], J["l_ankle"], J["r_big_toe"], J["l_big_toe"])
HEAD = (J["nose"], J["r_ear"], J["l_ear"], J["neck"])
NEAR_FAR_PERCENTILE = 5.0  # robust extremes of the ankle line
BAND = 0.15  # frames within this share of the near-far range count as "near"/"far"
TALLEST_PERCENTILE = 90.0  # EDN takes the tallest pose near each line; a high percentile is robust


def ground_and_height(seq: PoseSequence) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per frame: the ground (lowest foot point) y, the ankle-to-head height, and the feet's x
    (NaN where a frame lacks feet or head)."""
    kp, cf = seq.keypoints, seq.confidence
    feet_ok = cf[:, ANKLES] > 0
    feet_y = np.where(feet_ok, kp[:, ANKLES, 1], -np.inf).max(1)
    n_feet = feet_ok.sum(1)
    feet_x = np.where(feet_ok, kp[:, ANKLES, 0], 0).sum(1) / np.maximum(n_feet, 1)
    head_ok = cf[:, HEAD] > 0
    head_y = np.where(head_ok, kp[:, HEAD, 1], np.inf).min(1)
    valid = feet_ok.any(1) & head_ok.any(1)
    ground = np.where(valid, feet_y, np.nan)
    height = np.where(valid, feet_y - head_y, np.nan)
    return ground.astype(np.float64), height.astype(np.float64), np.where(valid, feet_x, np.nan)


@dataclass
class PoseStats:
    """Where a dancer stands: far/near ankle lines (pixels, y down), her height at each, and
    her median horizontal position; all in her own frame of ``size``."""

    far_y: float
    near_y: float
    far_height: float
    near_height: float
    centre_x: float
    size: tuple[int, int]

    @classmethod
    def of(cls, seq: PoseSequence) -> "PoseStats":
        ground, height, feet_x = ground_and_height(seq)
        ok = np.isfinite(ground) & (height > 0)
        if not ok.any():
            raise ValueError("cannot normalize poses: no frame shows both feet and head")
        g, h = ground[ok], height[ok]
        far, near = np.percentile(g, NEAR_FAR_PERCENTILE), np.percentile(g, 100 - NEAR_FAR_PERCENTILE)
        band = max(BAND * (near - far), 0.01 * seq.size[1])
        far_h = np.percentile(h[g <= far + band], TALLEST_PERCENTILE)
        near_h = np.percentile(h[g >= near - band], TALLEST_PERCENTILE)
        return cls(
            float(far),
            float(near),
            float(far_h),
            float(near_h),
            float(np.median(feet_x[ok])),
            (int(seq.size[0]), int(seq.size[1])),
        )

    def to_dict(self) -> dict:
        d = asdict(self)
        d["size"] = list(self.size)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "PoseStats":
        d = dict(d)
        d["size"] = tuple(int(v) for v in d["size"])
        return cls(**{k: float(v) if k != "size" else v for k, v in d.items()})


config_check.register("pose_stats", PoseStats)  # the dancer metadata's schema, from these fields


class PoseNormalizer:
    """``PoseNormalizer.fit(source, target).apply(seq)`` maps source-frame poses into the
    target's frame (the target's image size, ankle lines and body height)."""

    def __init__(self, source: PoseStats, target: PoseStats):
        self.source, self.target = source, target

    @classmethod
    def fit(cls, source: PoseSequence | PoseStats, target: PoseSequence | PoseStats) -> "PoseNormalizer":
        s = source if isinstance(source, PoseStats) else PoseStats.of(source)
        t = target if isinstance(target, PoseStats) else PoseStats.of(target)
        return cls(s, t)

    def scale_and_line(self, ground_y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-frame scale and the target ground line for source ground positions."""
        s, t = self.source, self.target
        span = s.near_y - s.far_y
        if span < 1e-3 * s.size[1]:  # the source never moves in depth: use her mean line
            alpha = np.full_like(ground_y, 0.5)
        else:
            alpha = np.clip((ground_y - s.far_y) / span, -0.5, 1.5)
        scale_far = t.far_height / max(s.far_height, 1e-6)
        scale_near = t.near_height / max(s.near_height, 1e-6)
        scale = scale_far + alpha * (scale_near - scale_far)
        line = t.far_y + alpha * (t.near_y - t.far_y)
        return scale, line

    def apply(self, seq: PoseSequence) -> PoseSequence:
        ground, _, feet_x = ground_and_height(seq)
        # Frames without feet or head borrow the nearest valid frame's ground (held, not guessed).
        ok = np.isfinite(ground)
        if not ok.any():
            raise ValueError("cannot normalize poses: no frame shows both feet and head")
        idx = np.arange(len(seq))
        ground = np.interp(idx, idx[ok], ground[ok])
        feet_x = np.interp(idx, idx[ok], feet_x[ok])
        scale, line = self.scale_and_line(ground)
        anchor = np.stack([feet_x, ground], -1)[:, None, :]
        new_x = self.target.centre_x + (feet_x - self.source.centre_x) * scale
        new_anchor = np.stack([new_x, line], -1)[:, None, :]
        kp = (seq.keypoints - anchor) * scale[:, None, None] + new_anchor
        kp = np.where((seq.confidence > 0)[..., None], kp, 0).astype(np.float32)
        meta = dict(seq.meta, pose_normalized=True)
        return PoseSequence(kp, seq.confidence.copy(), seq.fps, self.target.size, seq.style, meta)
