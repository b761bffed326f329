"""Poses -> label maps: the stick figure the renderer is conditioned on.

RGB mode draws every limb in its fixed colour from ``generator.skeleton.LIMB_COLOURS``;
per-limb mode gives one channel per limb (values in [0, 1]). Lines are anti-aliased and
their width scales with the image; limbs touching a missing joint are left out.
"""
from __future__ import annotations

import cv2
import numpy as np

from generator.skeleton import LIMB_COLOURS, LIMBS, N_LIMBS

SUBPIXEL_BITS = 4  # OpenCV's fixed-point drawing: positions to 1/16 pixel


def limb_width(size: tuple[int, int]) -> int:
    return max(1, int(round(min(size) / 64)))


def _pts(kp: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(kp, np.float64) * (1 << SUBPIXEL_BITS)).astype(np.int32)


def draw_skeleton(keypoints: np.ndarray, confidence: np.ndarray, size: tuple[int, int],
                  image: np.ndarray | None = None, width: int | None = None,
                  joints: bool = True) -> np.ndarray:
    """Draw one pose (21, 2) as a coloured stick figure; returns (H, W, 3) uint8 RGB.

    ``image`` (RGB uint8) is drawn over in place when given, else a black canvas is used.
    """
    w, h = int(size[0]), int(size[1])
    canvas = np.zeros((h, w, 3), np.uint8) if image is None else image
    width = limb_width(size) if width is None else width
    p = _pts(keypoints)
    present = np.asarray(confidence) > 0
    for (a, b), colour in zip(LIMBS, LIMB_COLOURS):
        if present[a] and present[b]:
            cv2.line(canvas, tuple(p[a]), tuple(p[b]), colour, width, cv2.LINE_AA, SUBPIXEL_BITS)
    if joints:
        for j in np.flatnonzero(present):
            cv2.circle(canvas, tuple(p[j]), (width + 1) << (SUBPIXEL_BITS - 1), (255, 255, 255), -1,
                       cv2.LINE_AA, SUBPIXEL_BITS)
    return canvas


def draw_limb_channels(keypoints: np.ndarray, confidence: np.ndarray, size: tuple[int, int],
                       width: int | None = None) -> np.ndarray:
    """One float32 channel per limb, (N_LIMBS, H, W) in [0, 1]."""
    w, h = int(size[0]), int(size[1])
    width = limb_width(size) if width is None else width
    out = np.zeros((N_LIMBS, h, w), np.uint8)
    p = _pts(keypoints)
    present = np.asarray(confidence) > 0
    for i, (a, b) in enumerate(LIMBS):
        if present[a] and present[b]:
            cv2.line(out[i], tuple(p[a]), tuple(p[b]), 255, width, cv2.LINE_AA, SUBPIXEL_BITS)
    return out.astype(np.float32) / 255.0


def label_channels(mode: str) -> int:
    if mode == "rgb":
        return 3
    if mode == "limbs":
        return N_LIMBS
    raise ValueError(f"label mode must be 'rgb' or 'limbs', got {mode!r}")


def label_map(keypoints: np.ndarray, confidence: np.ndarray, size: tuple[int, int],
              mode: str = "rgb") -> np.ndarray:
    """The network input for one pose: (C, H, W) float32 in [-1, 1]."""
    if mode == "rgb":
        img = draw_skeleton(keypoints, confidence, size, joints=False)
        return img.transpose(2, 0, 1).astype(np.float32) / 127.5 - 1.0
    label_channels(mode)
    return draw_limb_channels(keypoints, confidence, size) * 2.0 - 1.0
