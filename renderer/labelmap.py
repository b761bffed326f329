"""Poses -> label maps: the stick figure the renderer is conditioned on.

RGB mode draws every limb in its fixed colour from ``generator.contract.skeleton.LIMB_COLOURS``;
per-limb mode gives one channel per limb (values in [0, 1]). Lines are anti-aliased and
their width scales with the image; limbs touching a missing joint are left out.

"fields" mode adds to the RGB stick figure what a thin line cannot say to a small network:
for each body part (head, torso, two arms, two legs) the exact distance of every nearby
pixel to that part's bones, as a ramp (1 on the bone, 0 at ``FIELD_REACH`` of the image
size), so a limb's outline is a threshold of a local value; and every pixel's coordinates
in the body's own frame (origin at the neck, axes along and across the spine, unit the
spine length), which clothing patterns and body parts follow as the dancer turns and leans.
"""

from __future__ import annotations

import cv2
import numpy as np

from generator.contract.skeleton import J, LIMB_COLOURS, LIMBS, N_LIMBS

SUBPIXEL_BITS = 4  # OpenCV's fixed-point drawing: positions to 1/16 pixel
LABEL_MODES = ("rgb", "limbs", "fields")

# Body parts as groups of limb indices into LIMBS (the fields mode has one distance ramp each).
BODY_PARTS = {
    "head": (0, 1, 2),
    "torso": (3, 7, 11, 12, 16),
    "r_arm": (4, 5, 6),
    "l_arm": (8, 9, 10),
    "r_leg": (13, 14, 15),
    "l_leg": (17, 18, 19),
}
FIELD_REACH = 0.1  # distance ramps fall to 0 at this fraction of the image size
BODY_FRAME_SPAN = 2.0  # body-frame coordinates are clipped at +-2 spine lengths, then scaled to +-1


def limb_width(size: tuple[int, int]) -> int:
    return max(1, int(round(min(size) / 64)))


def _pts(kp: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(kp, np.float64) * (1 << SUBPIXEL_BITS)).astype(np.int32)


def draw_skeleton(
    keypoints: np.ndarray,
    confidence: np.ndarray,
    size: tuple[int, int],
    image: np.ndarray | None = None,
    width: int | None = None,
    joints: bool = True,
) -> np.ndarray:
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
            cv2.circle(
                canvas, tuple(p[j]), (width + 1) << (SUBPIXEL_BITS - 1), (255, 255, 255), -1, cv2.LINE_AA, SUBPIXEL_BITS
            )
    return canvas


def draw_limb_channels(
    keypoints: np.ndarray, confidence: np.ndarray, size: tuple[int, int], width: int | None = None
) -> np.ndarray:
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


def part_distance_ramps(keypoints: np.ndarray, confidence: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(len(BODY_PARTS), H, W) float32 in [0, 1]: 1 - distance to the part's nearest bone / reach.

    Exact segment distances (not a raster distance transform), so outlines stay sub-pixel;
    each bone is only evaluated in its bounding box grown by the reach, on squared
    distances (one square root per part, over the box that holds all its bones)."""
    w, h = int(size[0]), int(size[1])
    reach = FIELD_REACH * min(w, h)
    kp = np.asarray(keypoints, np.float32)
    present = np.asarray(confidence) > 0
    out = np.zeros((len(BODY_PARTS), h, w), np.float32)
    for g, limbs in enumerate(BODY_PARTS.values()):
        boxes = []
        for i in limbs:
            a, b = LIMBS[i]
            if not (present[a] and present[b]):
                continue
            x0, y0 = np.floor(np.minimum(kp[a], kp[b]) - reach).astype(int)
            x1, y1 = np.ceil(np.maximum(kp[a], kp[b]) + reach).astype(int) + 1
            box = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
            if box[0] < box[2] and box[1] < box[3]:
                boxes.append((i, box))
        if not boxes:
            continue
        ux0, uy0 = min(b[0] for _, b in boxes), min(b[1] for _, b in boxes)
        ux1, uy1 = max(b[2] for _, b in boxes), max(b[3] for _, b in boxes)
        d2 = np.full((uy1 - uy0, ux1 - ux0), reach * reach, np.float32)
        for i, (x0, y0, x1, y1) in boxes:
            pa, pb = kp[LIMBS[i][0]], kp[LIMBS[i][1]]
            d = pb - pa
            xs = np.arange(x0, x1, dtype=np.float32) - pa[0]
            ys = np.arange(y0, y1, dtype=np.float32)[:, None] - pa[1]
            t = np.clip((xs * d[0] + ys * d[1]) * (1.0 / max(float(d @ d), 1e-6)), 0.0, 1.0)
            ex, ey = xs - t * d[0], ys - t * d[1]
            view = d2[y0 - uy0 : y1 - uy0, x0 - ux0 : x1 - ux0]
            np.minimum(view, ex * ex + ey * ey, out=view)
        np.sqrt(d2, out=d2)
        out[g, uy0:uy1, ux0:ux1] = 1.0 - d2 * (1.0 / reach)
    return out


def body_frame(keypoints: np.ndarray, confidence: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(2, H, W) float32 in [-1, 1]: each pixel's (across, along) coordinates from the neck,
    in spine lengths (neck to mid hip), clipped at BODY_FRAME_SPAN. Zero without a spine."""
    w, h = int(size[0]), int(size[1])
    out = np.zeros((2, h, w), np.float32)
    neck, hip = J["neck"], J["mid_hip"]
    if not (confidence[neck] > 0 and confidence[hip] > 0):
        return out
    origin = np.asarray(keypoints[neck], np.float32)
    down = np.asarray(keypoints[hip], np.float32) - origin
    length = float(np.hypot(*down))
    if length < 1.0:
        return out
    down /= length
    across = np.array([-down[1], down[0]], np.float32)
    xs = (np.arange(w, dtype=np.float32) - origin[0])[None, :]
    ys = (np.arange(h, dtype=np.float32) - origin[1])[:, None]
    scale = 1.0 / (length * BODY_FRAME_SPAN)
    out[0] = np.clip((xs * across[0] + ys * across[1]) * scale, -1, 1)
    out[1] = np.clip((xs * down[0] + ys * down[1]) * scale, -1, 1)
    return out


def label_channels(mode: str) -> int:
    if mode == "rgb":
        return 3
    if mode == "limbs":
        return N_LIMBS
    if mode == "fields":
        return 3 + len(BODY_PARTS) + 2
    raise ValueError(f"label mode must be one of {', '.join(LABEL_MODES)}, got {mode!r}")


def label_map(keypoints: np.ndarray, confidence: np.ndarray, size: tuple[int, int], mode: str = "rgb") -> np.ndarray:
    """The network input for one pose: (C, H, W) float32 in [-1, 1]."""
    if mode in ("rgb", "fields"):
        img = draw_skeleton(keypoints, confidence, size, joints=False)
        rgb = img.transpose(2, 0, 1).astype(np.float32) / 127.5 - 1.0
        if mode == "rgb":
            return rgb
        ramps = part_distance_ramps(keypoints, confidence, size) * 2.0 - 1.0
        return np.concatenate([rgb, ramps, body_frame(keypoints, confidence, size)])
    label_channels(mode)
    return draw_limb_channels(keypoints, confidence, size) * 2.0 - 1.0
