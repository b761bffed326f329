"""Poses of the dancer in a video, for taking a style from a reference video
(``--style REF.mp4``). The same detector and one-dancer tracking as
``dance2video-train prepare``, without writing a data set."""

from __future__ import annotations

import os
from pathlib import Path


from generator.contract.constants import FPS
from generator.contract.errors import InputError
from generator.contract.poses import PoseSequence

from renderer.detect.tracking import TrackConfig, track_video
from renderer.detect.backends import make_backend
from renderer.video import video_info

MAX_REFERENCE_SECONDS = 30.0  # a style needs a few seconds of dance, not a whole film
MAX_GAP_FRAMES = 8


def poses_from_video(
    path: str | os.PathLike, max_seconds: float = MAX_REFERENCE_SECONDS, progress: bool = False
) -> PoseSequence:
    """The tracked dancer's 21-joint poses, gaps of up to 8 frames filled, at the project fps."""
    path = Path(path)
    info = video_info(path)
    max_frames = max(2, int(max_seconds * info["fps"]))
    with make_backend() as backend:
        kp, cf, found, _, size, _ = track_video(path, backend, TrackConfig(), max_frames, progress)
    if found.mean() < 0.5:
        raise InputError(path, f"the dancer is visible in only {found.mean():.0%} of the frames")
    seq = PoseSequence(kp, cf, info["fps"], size, meta={"source": str(path)}).fill_gaps(MAX_GAP_FRAMES)
    return seq.resample(FPS) if abs(info["fps"] - FPS) > 1e-3 else seq
