"""Fixed-length training windows over ``DanceClip``s with deterministic augmentation, and a
tiny in-memory music-and-dance set for tests."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from generator.contract import skeleton
from generator.contract.constants import BEAT, FPS, N_FEATURES, ONSET, RMS
from generator.music import FeatureStats
from generator.sampling import mirror_normalized as mirror_poses
from generator.contract.poses import PoseSequence
from train.data.datasets import DanceClip


@dataclass
class Augment:
    mirror: float = 0.5  # probability of a left-right flip
    scale: tuple[float, float] = (0.9, 1.1)  # body size factor range (about the mid hip)
    warp: tuple[float, float] = (0.9, 1.1)  # time stretch range (source frames per output frame)

    @classmethod
    def none(cls) -> "Augment":
        return cls(0.0, (1.0, 1.0), (1.0, 1.0))


def mirror_with_confidence(kp: np.ndarray, cf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Left-right flip of body-centred poses: x -> -x and left/right joints swapped (the
    music is unchanged). Its own inverse."""
    return mirror_poses(kp), cf[..., skeleton.MIRROR].copy()


def warp_window(
    features: np.ndarray, kp: np.ndarray, cf: np.ndarray, start: float, rate: float, length: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Output frame i samples source time start + i * rate (linear interpolation), the same
    for music features and poses so they stay aligned. Beat flags are moved, not blurred: a
    source beat frame lands on the output frame whose interval holds its time. A joint is
    present only where both neighbouring source frames have it."""
    n = len(features)
    src = start + np.arange(length) * rate
    i0 = np.clip(np.floor(src).astype(int), 0, n - 1)
    i1 = np.clip(i0 + 1, 0, n - 1)
    w = (src - i0).clip(0, 1).astype(np.float32)
    f = features[i0] * (1 - w[:, None]) + features[i1] * w[:, None]
    beats = np.flatnonzero(features[:, BEAT] > 0.5)
    f[:, BEAT] = 0.0
    out_idx = np.floor((beats + 0.5 - start) / rate).astype(int)
    f[out_idx[(out_idx >= 0) & (out_idx < length)], BEAT] = 1.0
    k = kp[i0] * (1 - w[:, None, None]) + kp[i1] * w[:, None, None]
    c0, c1 = cf[i0], cf[i1]
    c = np.where((c0 > 0) & (c1 > 0), c0 * (1 - w[:, None]) + c1 * w[:, None], 0).astype(np.float32)
    k = np.where((c > 0)[..., None], k, 0)
    return f.astype(np.float32), k.astype(np.float32), c


class ClipWindows(torch.utils.data.Dataset):
    """Windows of ``window`` frames every ``stride`` frames over each clip.

    Item: dict(features (T_w, 36) standardised by ``stats`` (fitted on these clips when not
    given), poses (T_w, 21, 2) body-centred and height-scaled once per clip (travel within a
    clip survives), confidence (T_w, 21), style (long id), clip (index)). Augmentation is
    drawn from a generator seeded by (seed, epoch, index): the same item is the same tensor
    in any worker and any order; call ``set_epoch`` to draw anew.
    """

    def __init__(
        self,
        clips: list[DanceClip],
        window: int = 120,
        stride: int | None = None,
        style_to_id: dict[str, int] | None = None,
        augment: Augment | None = None,
        stats: FeatureStats | None = None,
        seed: int = 0,
    ):
        if window < 2:
            raise ValueError(f"window must be at least 2 frames, got {window}")
        self.window, self.stride = int(window), int(stride or max(1, window // 2))
        self.augment = augment or Augment.none()
        self.seed, self.epoch = int(seed), 0
        self.style_to_id = style_to_id or {s: i for i, s in enumerate(sorted({c.style for c in clips}))}
        unknown = sorted({c.style for c in clips} - set(self.style_to_id))
        if unknown:
            raise ValueError(f"styles {unknown} are not in style_to_id {sorted(self.style_to_id)}")
        self.stats = stats or FeatureStats.fit([c.features for c in clips])
        self.clips = clips
        self._features = [self.stats.apply(c.features) for c in clips]
        self._poses = []
        for c in clips:
            kp, _, _ = skeleton.normalize(c.poses.keypoints, c.poses.confidence)
            self._poses.append((kp, c.poses.confidence))
        self.index = [(ci, s) for ci, c in enumerate(clips) for s in range(0, len(c) - self.window + 1, self.stride)]
        self.skipped = [c.song for c in clips if len(c) < self.window]

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> dict:
        ci, start = self.index[i]
        feats, (kp, cf) = self._features[ci], self._poses[ci]
        a = self.augment
        g = torch.Generator().manual_seed((self.seed * 1_000_003 + self.epoch) * 10_000_019 + i)
        u = torch.rand(3, generator=g, dtype=torch.float64).tolist()
        rate = a.warp[0] + (a.warp[1] - a.warp[0]) * u[0]
        # Keep the stretched span inside the clip: shift the start back if needed.
        span = (self.window - 1) * rate
        src_start = float(min(start, max(0.0, len(feats) - 1 - span)))
        if rate == 1.0:
            s0 = int(src_start)
            f, k, c = feats[s0 : s0 + self.window], kp[s0 : s0 + self.window], cf[s0 : s0 + self.window]
        else:
            f, k, c = warp_window(feats, kp, cf, src_start, rate, self.window)
        k = k * (a.scale[0] + (a.scale[1] - a.scale[0]) * u[1])
        if u[2] < a.mirror:
            k, c = mirror_with_confidence(k, c)
        return {
            "features": torch.from_numpy(np.ascontiguousarray(f, np.float32)),
            "poses": torch.from_numpy(np.ascontiguousarray(k, np.float32)),
            "confidence": torch.from_numpy(np.ascontiguousarray(c, np.float32)),
            "style": torch.tensor(self.style_to_id[self.clips[ci].style], dtype=torch.long),
            "clip": torch.tensor(ci, dtype=torch.long),
        }


# --- a tiny music-and-dance set for tests -----------------------------------------------

TOY_STYLES = ("popping", "locking", "anime")


def _toy_features(rng: np.random.Generator, n: int, tempo: float) -> np.ndarray:
    """Feature rows shaped like real ones: beat flags at ``tempo``, onset and RMS peaks on
    beats, slowly drifting timbre (MFCC) and a chord (chroma) per bar."""
    period = FPS * 60.0 / tempo
    phase = (np.arange(n) % period) / period
    f = np.zeros((n, N_FEATURES), np.float32)
    f[:, :20] = np.cumsum(rng.normal(0, 0.05, (n, 20)), 0) + rng.normal(0, 1, 20)
    bar = (np.arange(n) // (4 * period)).astype(int)
    chords = rng.integers(0, 12, bar.max() + 1)
    f[np.arange(n), 20 + chords[bar]] = 1.0
    f[:, 32] = 0.5 + 0.05 * np.sin(np.arange(n) / 17.0)
    pulse = np.exp(-phase * 6.0)
    f[:, RMS] = 0.05 + 0.1 * pulse
    f[:, ONSET] = 4.0 * pulse + rng.random(n) * 0.3
    beats = (np.arange(0, n, period) + 1e-6).astype(int)
    f[beats[beats < n], BEAT] = 1.0
    return f


_TOY_MOVES = {  # joint -> (axis, amplitude in body heights, cycles per beat, sharpness)
    "popping": {"r_wrist": (1, 0.12, 1.0, 8.0), "l_wrist": (1, 0.12, 1.0, 8.0), "r_elbow": (0, 0.05, 1.0, 8.0)},
    "locking": {"r_knee": (1, 0.06, 0.5, 3.0), "l_knee": (1, 0.06, 0.5, 3.0), "r_wrist": (0, 0.15, 0.5, 3.0)},
    "anime": {"nose": (0, 0.04, 0.25, 0.0), "l_wrist": (0, 0.18, 0.25, 0.0), "r_wrist": (0, -0.18, 0.25, 0.0)},
}


def _toy_rest_pose() -> np.ndarray:
    """A standing figure in body heights (y down, mid hip at 0)."""
    J = skeleton.J
    p = np.zeros((skeleton.N_JOINTS, 2), np.float32)
    pts = {
        "nose": (0, -0.45),
        "neck": (0, -0.33),
        "r_shoulder": (-0.1, -0.33),
        "r_elbow": (-0.14, -0.17),
        "r_wrist": (-0.15, -0.02),
        "l_shoulder": (0.1, -0.33),
        "l_elbow": (0.14, -0.17),
        "l_wrist": (0.15, -0.02),
        "mid_hip": (0, 0),
        "r_hip": (-0.06, 0),
        "r_knee": (-0.07, 0.25),
        "r_ankle": (-0.07, 0.48),
        "l_hip": (0.06, 0),
        "l_knee": (0.07, 0.25),
        "l_ankle": (0.07, 0.48),
        "r_ear": (-0.03, -0.46),
        "l_ear": (0.03, -0.46),
        "r_hand": (-0.15, 0.02),
        "l_hand": (0.15, 0.02),
        "r_big_toe": (-0.1, 0.52),
        "l_big_toe": (0.1, 0.52),
    }
    for name, xy in pts.items():
        p[J[name]] = xy
    return p


def make_toy_clips(
    n_songs: int = 3,
    seconds: float = 8.0,
    styles: tuple[str, ...] = TOY_STYLES,
    seed: int = 0,
    size: tuple[int, int] = (256, 256),
) -> list[DanceClip]:
    """Every style danced to every toy song: moves locked to the beat, one style's moves
    clearly unlike another's. Deterministic in ``seed``; a second of data builds in ~1 ms."""
    rng = np.random.default_rng(seed)
    n = int(round(seconds * FPS))
    rest = _toy_rest_pose()
    height = 0.8 * size[1]
    clips = []
    for song in range(n_songs):
        tempo = float(rng.uniform(95, 130))
        feats = _toy_features(rng, n, tempo)
        beat_phase = np.arange(n) * tempo / 60.0 / FPS  # beats elapsed
        for style in styles:
            moves = _TOY_MOVES.get(style, _TOY_MOVES[TOY_STYLES[len(style) % 3]])
            kp = np.repeat(rest[None], n, 0)
            for name, (axis, amp, cycles, sharp) in moves.items():
                ph = 2 * math.pi * cycles * beat_phase
                wave = np.tanh(sharp * np.sin(ph)) / np.tanh(sharp) if sharp > 0 else np.sin(ph)
                kp[:, skeleton.J[name], axis] += amp * wave
            kp[:, :, 0] += 0.02 * np.sin(2 * math.pi * beat_phase / 8)[:, None]  # a little travel
            kp = kp + rng.normal(0, 0.002, kp.shape)
            px = kp * height + np.array([size[0] / 2, size[1] * 0.55])
            cf = np.ones((n, skeleton.N_JOINTS), np.float32)
            poses = PoseSequence(px.astype(np.float32), cf, FPS, size, style, {"source": "toy", "tempo": tempo})
            clips.append(DanceClip(feats.copy(), poses, style, f"toy{song:03d}"))
    return clips
