"""The camera's own motion in a dancer video, so a hand-held or drifting camera can be held still.

A phone on a shelf still drifts and shakes by a few pixels: then the median of the frames is a
blurred room, each frame's room sits off that plate, and a renderer trained on it learns to paint
the room (measured on the tai chi clip: 10 px of drift at 640 px over 17 s). ``camera_motion``
finds, for each frame, the rotation + scale + shift that takes the reference view of the room onto
that frame: corners of the room followed by Lucas-Kanade optical flow, fitted through RANSAC, on
small grey frames with the dancer masked out. The
reference is the room's median over the video (a passer-by is not in it), so the stabilised camera
sits where it was on average; a second round aligns to the median of the first round's stabilised
frames, which is sharp. A frame whose alignment fails keeps its neighbour's map.

Maps are 2x3, reference pixels -> source pixels: ``stabilise`` resamples a
source frame into the reference view, ``to_reference`` moves points there, and
``to_source`` takes a reference-view image back to a frame's own view (for judging a rendered
frame against the real one where the camera really was). ``background_plate`` (the room's
median with the dancer masked out) serves both this module's reference and ``prepare``'s plates.
"""

from __future__ import annotations

import cv2
import numpy as np

ANALYSIS_SIDE = 320  # the longer side of the grey frames the camera is followed on
STILL_BELOW_PX = 0.5  # largest motion (source pixels) under which the camera counts as fixed
MAX_CORNERS = 400  # room corners followed from the reference into each frame
MIN_AGREEING = 12  # RANSAC inliers a frame's map needs (else it keeps its neighbour's)
AGREEING_SHARE = 0.3  # ... and at least this share of the corners followed


def identity(n: int) -> np.ndarray:
    return np.repeat(np.eye(2, 3, dtype=np.float32)[None], n, 0)


def background_plate(frames: list[np.ndarray], masks: list[np.ndarray]) -> tuple[np.ndarray, float]:
    """Median over frames of the pixels where the dancer is not (``masks`` > 0); holes
    inpainted. ``frames`` are (H, W, 3) or (H, W) uint8. Returns (uint8 plate of the frames'
    shape, fraction of pixels seen at least once)."""
    grey = frames[0].ndim == 2
    # (H, W, C, N): the sort runs along memory
    stack = np.stack([f[..., None] if grey else f for f in frames], -1).astype(np.uint16)
    hidden = np.stack(masks, -1) > 0  # (H, W, N)
    stack[np.broadcast_to(hidden[:, :, None], stack.shape)] = 256  # sorts after every real value
    stack.sort(axis=-1)
    n = (~hidden).sum(-1)  # frames a pixel is visible in
    seen = n > 0
    pick = lambda i: np.take_along_axis(stack, np.broadcast_to(i[:, :, None, None], (*stack.shape[:3], 1)), -1)[..., 0]
    lo, hi = pick(np.maximum((n - 1) // 2, 0)), pick(np.maximum(n // 2, 0))
    plate = np.where(seen[..., None], (lo.astype(np.float32) + hi) / 2, 0).round().astype(np.uint8)
    if not seen.all():
        plate = cv2.inpaint(plate, (~seen).astype(np.uint8), 5, cv2.INPAINT_TELEA)
    return (plate.reshape(seen.shape) if grey else plate), float(seen.mean())


def _median_room(frames: np.ndarray, hidden: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The room's plate of grey ``frames`` (N, H, W) with the dancer ``hidden`` (N, H, W), and
    where it saw the room (eroded, so no corner sits on an inpainted edge)."""
    room, _ = background_plate(list(frames), list(hidden))
    seen = (~hidden).any(0).astype(np.uint8)
    return room, cv2.erode(seen, np.ones((7, 7), np.uint8)) > 0


def _align(
    template: np.ndarray,
    room_seen: np.ndarray,
    frames: np.ndarray,
    visible: np.ndarray,
    init: np.ndarray,
    threshold: float,
) -> tuple[np.ndarray, int]:
    """Maps template -> each frame: corners of the template's room followed into the frame by
    pyramidal Lucas-Kanade (from where the last frame's map puts them: a camera moves smoothly),
    those on the dancer dropped, and a rotation + scale + shift fitted through RANSAC, so a second
    person or a waving arm cannot pull the room along. A frame with too few points that agree
    keeps the last map; returns the maps and how many frames that was. ``threshold``: RANSAC's
    reprojection error allowed, pixels."""
    pts = cv2.goodFeaturesToTrack(template, MAX_CORNERS, 0.01, 5, mask=room_seen.astype(np.uint8))
    warps, failed = init.copy(), 0
    if pts is None or len(pts) < MIN_AGREEING:
        return warps, len(frames)
    pts = pts.reshape(-1, 2).astype(np.float32)
    last = init[0].astype(np.float64)
    h, w = template.shape
    for t in range(len(frames)):
        guess = (pts @ last[:, :2].T + last[:, 2]).astype(np.float32)
        found, status, _ = cv2.calcOpticalFlowPyrLK(
            template, frames[t], pts, guess.copy(), winSize=(21, 21), maxLevel=3, flags=cv2.OPTFLOW_USE_INITIAL_FLOW
        )
        ok = status.ravel() == 1
        xi, yi = np.clip(found[:, 0].round(), 0, w - 1).astype(int), np.clip(found[:, 1].round(), 0, h - 1).astype(int)
        ok &= visible[t][yi, xi]
        m = None
        if ok.sum() >= MIN_AGREEING:
            m, inliers = cv2.estimateAffinePartial2D(
                pts[ok], found[ok], method=cv2.RANSAC, ransacReprojThreshold=threshold, maxIters=2000, confidence=0.999
            )
            if m is not None and int(inliers.sum()) < max(MIN_AGREEING, AGREEING_SHARE * ok.sum()):
                m = None
        if m is None:
            failed += 1
        else:
            last = m
        warps[t] = last
    return warps, failed


def camera_motion(frames: np.ndarray, hidden: np.ndarray, scale: float) -> tuple[np.ndarray, dict]:
    """Maps (N, 2, 3), reference -> source pixels, for small grey ``frames`` (N, h, w) uint8 taken
    from the source at ``scale`` (small = source * scale), with the dancer's pixels ``hidden``
    (N, h, w) bool. Identity maps when the camera moved less than STILL_BELOW_PX. Also returns
    what was found: the most any pixel moved, the largest turn, and frames whose alignment failed."""
    n = len(frames)
    pick = np.linspace(0, n - 1, min(n, 40)).round().astype(int)
    warps, failed = identity(n), 0
    # The median first: it holds no passer-by, but over a drifting camera it is a blur, so its
    # points are followed loosely; then the sharp median of the frames that stabilised.
    template, seen = _median_room(frames[pick], hidden[pick])
    for threshold in (3.0, 1.0):
        warps, failed = _align(template, seen, frames, ~hidden, warps, threshold)
        held = np.stack(
            [
                cv2.warpAffine(frames[t], warps[t], frames.shape[2:0:-1], flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
                for t in pick
            ]
        )
        gone = np.stack(
            [
                cv2.warpAffine(
                    hidden[t].astype(np.uint8),
                    warps[t],
                    frames.shape[2:0:-1],
                    flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                    borderValue=1,
                )
                for t in pick
            ]
        ).astype(bool)
        template, seen = _median_room(held, gone)
    src = warps.copy()
    src[:, :, 2] /= scale  # a rotation or zoom is the same at any scale; a shift scales with it
    h, w = np.array(frames.shape[1:]) / scale
    corners = np.array([[0, 0], [w, 0], [0, h], [w, h]], np.float32)
    moved = np.einsum("nij,kj->nki", src[:, :, :2], corners) + src[:, None, :, 2] - corners
    reach = float(np.linalg.norm(moved, axis=-1).max()) if n else 0.0  # the most any pixel moves
    turn = float(np.degrees(np.abs(np.arctan2(src[:, 1, 0], src[:, 0, 0])).max())) if n else 0.0
    still = reach < STILL_BELOW_PX
    info = {
        "camera": "fixed" if still else "stabilised",
        "largest_motion_px": round(reach, 2),
        "largest_turn_deg": round(turn, 3),
        "alignment_failed": int(failed),
    }
    return (identity(n) if still else src.astype(np.float32)), info


def scaled(warp: np.ndarray, scale: float) -> np.ndarray:
    """A map between source pixels as a map between pixels of the source resized by ``scale``."""
    out = np.array(warp, np.float32, copy=True)
    out[..., 2] *= scale
    return out


def stabilise(
    frame: np.ndarray, warp: np.ndarray, border: int = cv2.BORDER_REPLICATE, interpolation: int = cv2.INTER_LINEAR
) -> np.ndarray:
    """A source frame resampled into the reference view (same size)."""
    h, w = frame.shape[:2]
    return cv2.warpAffine(frame, warp, (w, h), flags=interpolation | cv2.WARP_INVERSE_MAP, borderMode=border)


def to_source(
    image: np.ndarray, warp: np.ndarray, border: int = cv2.BORDER_REPLICATE, interpolation: int = cv2.INTER_LINEAR
) -> np.ndarray:
    """A reference-view image resampled into a frame's own view (same size)."""
    h, w = image.shape[:2]
    return cv2.warpAffine(image, warp, (w, h), flags=interpolation, borderMode=border)


def to_reference(points: np.ndarray, warp: np.ndarray) -> np.ndarray:
    """(..., 2) source points in the reference view."""
    inv = cv2.invertAffineTransform(np.asarray(warp, np.float64))
    return (points @ inv[:, :2].T + inv[:, 2]).astype(np.float32)


def to_source_points(points: np.ndarray, warp: np.ndarray) -> np.ndarray:
    """(..., 2) reference-view points in a frame's own view."""
    w = np.asarray(warp, np.float64)
    return (points @ w[:, :2].T + w[:, 2]).astype(np.float32)
