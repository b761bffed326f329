"""Turning a style request into a style embedding c_s: a known name (its stored mean
embedding), a mix string "hiphop:0.7,jazz:0.3", a reference pose clip (PoseSequence
or .npz path, through the style producer) or raw prototype weights (d_w numbers)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from generator.contract import skeleton
from generator.contract.errors import InputError
from generator.contract.poses import PoseSequence

MAX_REFERENCE_WINDOWS = 16
MAX_REFERENCE_SECONDS = 600.0  # a reference clip's length, checked before it is resampled
# Names of styles that real motion replaced: the older files' street styles came from a rule
# choreographer; the shipped generator learns the same kinds of dance from real dancers.
STYLE_ALIASES = {"popping": "hiphop", "locking": "jazz", "anime": "modern"}


def resolve_name(name: str, known: list[str]) -> str:
    """A known style name, or the style that replaced an old one (STYLE_ALIASES)."""
    name = name.strip()
    if name not in known and STYLE_ALIASES.get(name) in known:
        return STYLE_ALIASES[name]
    check_name(name, known)
    return name


def parse_mix(text: str, known: list[str]) -> dict[str, float]:
    """'hiphop:0.7,jazz:0.3' -> {'hiphop': 0.7, 'jazz': 0.3} (weights >= 0, sum > 0).
    A bare name counts as weight 1."""
    mix: dict[str, float] = {}
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        name, _, weight = part.partition(":")
        try:
            w = float(weight) if weight.strip() else 1.0
        except ValueError:
            raise InputError(None, f"style mix {text!r}: weight {weight!r} of {name!r} is not a number") from None
        if not np.isfinite(w) or w < 0:
            raise InputError(None, f"style mix {text!r}: weight of {name!r} must be a number >= 0")
        name = resolve_name(name, known)
        mix[name] = mix.get(name, 0.0) + w
    if not mix or sum(mix.values()) <= 0:
        raise InputError(None, f"style mix {text!r} has no positive weight")
    return mix


def check_name(name: str, known: list[str]) -> None:
    if name not in known:
        raise InputError(None, f"unknown style {name!r}; known styles: {', '.join(known) or '(none)'}")


def normalized_clip(poses: PoseSequence, fps: float) -> np.ndarray:
    """A reference clip as (T, 42) body-centred units at the model's fps."""
    poses = poses.validate()
    # 75 kB of zeros can declare 130,000 frames at 1 fps: resampled to 30 fps, 6 GB.
    if poses.duration > MAX_REFERENCE_SECONDS:
        raise InputError(
            poses.meta.get("source"),
            f"reference clip is {poses.duration:.0f} s long (at most {MAX_REFERENCE_SECONDS:.0f} s)",
        )
    if abs(poses.fps - fps) > 1e-6:
        poses = poses.resample(fps)
    poses = poses.fill_gaps()
    try:
        kp, _, _ = skeleton.normalize(poses.keypoints, poses.confidence)
    except ValueError as err:
        raise InputError(poses.meta.get("source"), f"reference clip unusable as a style: {err}") from None
    return kp.reshape(len(kp), -1)


@torch.inference_mode()
def reference_embedding(producer, clip: np.ndarray, window: int) -> np.ndarray:
    """Mean c_s over up to 16 evenly spread windows of a (T, 42) normalized clip."""
    T = len(clip)
    if T < 4:
        raise InputError(None, f"reference clip is too short for a style ({T} frames; need at least 4)")
    n = min(MAX_REFERENCE_WINDOWS, max(1, T // window))
    w = min(window, T)
    starts = np.linspace(0, T - w, n).round().astype(int)
    batch = torch.from_numpy(np.stack([clip[s : s + w] for s in starts])).float()
    c_s, _ = producer(batch)
    return c_s.mean(0).numpy()


def style_embedding(
    style, names: list[str], means: np.ndarray, producer, window: int, fps: float
) -> tuple[np.ndarray, str]:
    """Return (c_s (d,), a short label) for any of the four style forms."""
    if isinstance(style, PoseSequence):
        return reference_embedding(producer, normalized_clip(style, fps), window), style.style or "reference"
    if isinstance(style, (os.PathLike, Path)) or (isinstance(style, str) and style.lower().endswith(".npz")):
        poses = PoseSequence.load(style)
        poses.meta = dict(poses.meta, source=str(style))
        return reference_embedding(producer, normalized_clip(poses, fps), window), Path(style).stem
    if isinstance(style, str):
        if ":" in style or "," in style:
            mix = parse_mix(style, names)
            total = sum(mix.values())
            c = sum(w / total * means[names.index(n)] for n, w in mix.items())
            return np.asarray(c, np.float32), ",".join(f"{n}:{w / total:.2f}" for n, w in mix.items())
        name = resolve_name(style, names)
        return means[names.index(name)].astype(np.float32), name
    weights = np.asarray(style, np.float32).reshape(-1)
    d_w = producer.memory.shape[0]
    if weights.shape[0] != d_w or not np.isfinite(weights).all() or (weights < 0).any() or weights.sum() <= 0:
        raise InputError(
            None, f"prototype weights must be {d_w} finite numbers >= 0 with a positive sum, got shape {weights.shape}"
        )
    with torch.inference_mode():
        c = producer.embed_weights(torch.from_numpy(weights / weights.sum())[None])[0].numpy()
    return c, "prototypes"
