"""Small drawn dancer folders for the renderer tests: a thick stick figure over a gradient."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from generator.contract.poses import PoseSequence
from generator.contract.skeleton import J, N_JOINTS, STANDING_POSE
from renderer.labelmap import draw_skeleton


def standing_pose(height: float, feet_y: float, centre_x: float) -> np.ndarray:
    kp = np.zeros((N_JOINTS, 2), np.float32)
    for name, (x, y) in STANDING_POSE.items():
        kp[J[name]] = (centre_x + (x - 0.5) * height, feet_y - (1.0 - y) * height)
    return kp


def dance(n: int, size: int, seed: int = 0, speed: float = 1.0) -> PoseSequence:
    """Arms and knees swinging, slight sway: a simple deterministic dance."""
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 2 * np.pi, 3)
    kps = []
    for t in range(n):
        kp = standing_pose(0.7 * size, 0.9 * size, size / 2 + 0.05 * size * np.sin(0.1 * speed * t + phase[0]))
        for side, sign in (("r", -1), ("l", 1)):
            swing = 0.15 * size * np.sin(0.2 * speed * t + phase[1] + (sign > 0) * np.pi)
            for j in (f"{side}_wrist", f"{side}_hand"):
                kp[J[j], 1] -= swing
            kp[J[f"{side}_elbow"], 1] -= swing / 2
            kp[J[f"{side}_knee"], 0] += sign * 0.03 * size * np.sin(0.15 * speed * t + phase[2])
        kps.append(kp)
    return PoseSequence(np.stack(kps), np.ones((n, N_JOINTS), np.float32), 30.0, (size, size))


def background(size: int) -> np.ndarray:
    y, x = np.mgrid[0:size, 0:size].astype(np.float32) / size
    return np.stack([160 + 60 * y, 150 + 40 * x, 200 - 60 * y], -1).astype(np.uint8)


def draw(kp: np.ndarray, cf: np.ndarray, size: int) -> np.ndarray:
    """The 'true' dancer: a thick stick figure in its limb colours over the background."""
    return draw_skeleton(kp, cf, (size, size), image=background(size).copy(), width=max(2, size // 20))


def make_dancer_folder(folder: Path, n: int = 12, size: int = 32, seed: int = 0, masks: bool = True) -> Path:
    seq = dance(n, size, seed)
    (folder / "frames").mkdir(parents=True)
    if masks:
        (folder / "masks").mkdir()
    for t in range(n):
        img = draw(seq.keypoints[t], seq.confidence[t], size)
        cv2.imwrite(str(folder / "frames" / f"{t:06d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        if masks:  # the figure = where the drawing differs from the empty background
            figure = np.abs(img.astype(int) - background(size)).sum(-1) > 0
            cv2.imwrite(str(folder / "masks" / f"{t:06d}.png"), figure.astype(np.uint8) * 255)
    seq.save(folder / "poses.npz")
    (folder / "meta.json").write_text(
        json.dumps({"source": "test", "fps": 30, "size": [size, size], "crop_box": [0, 0, size, size]})
    )
    return folder
