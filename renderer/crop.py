"""The dancer-centred crop and its way back into the full frame.

``follow_zoom_boxes``: one square box a frame that follows the dancer and zooms so the
figure fills most of the crop, smoothed in time so the camera glides rather than jitters,
and grown where smoothing would cut off a hand or foot. ``paste_back``: a frame rendered in
such a crop placed back into the full frame over the room's plate (with a feathered edge),
so a rendered dance can be shown where the dancer stood, and so quality can be judged in
the source video's own coordinates (a zooming crop must not flatter the figures).
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter1d, maximum_filter1d


def _interp(values: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Fill the frames where ``ok`` is False by linear interpolation (held at the ends)."""
    t = np.arange(len(values))
    idx = np.flatnonzero(ok)
    if values.ndim == 1:
        return np.interp(t, idx, values[idx])
    return np.stack([np.interp(t, idx, values[idx, i]) for i in range(values.shape[1])], 1)


def follow_zoom_boxes(
    boxes: np.ndarray,
    ok: np.ndarray,
    fps: float,
    margin: float = 1.15,
    sigma_s: float = 0.4,
    zoom_sigma_s: float = 1.0,
    min_side: float = 16.0,
) -> np.ndarray:
    """(T, 4) square crop boxes (x0, y0, x1, y1) in source pixels from per-frame dancer boxes
    (NaN rows or ``ok`` False where unknown).

    The centre is the box centre smoothed over ``sigma_s`` seconds; the side is ``margin``
    times the dancer's longer extent, first taken as the largest within +-``zoom_sigma_s``/2
    (so a kick or a raised arm does not zoom in and out) and then smoothed. Where smoothing
    lags a fast dancer, the box is shifted (not resized) just enough to keep them inside."""
    boxes = np.asarray(boxes, np.float64)
    ok = np.asarray(ok, bool) & np.isfinite(boxes).all(1)
    if not ok.any():
        raise ValueError("no frame with a dancer box")
    raw_side = np.maximum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]) * margin
    centre = (boxes[:, :2] + boxes[:, 2:]) / 2
    side = _interp(np.where(ok, raw_side, 0), ok)
    centre = _interp(np.where(ok[:, None], centre, 0), ok)
    window = max(1, int(round(zoom_sigma_s * fps)) | 1)
    side = gaussian_filter1d(maximum_filter1d(side, window, mode="nearest"), zoom_sigma_s * fps / 2, mode="nearest")
    side = np.maximum(np.maximum(side, min_side), np.where(ok, raw_side, 0))  # never cut the figure
    centre = gaussian_filter1d(centre, sigma_s * fps, axis=0, mode="nearest")
    half = side[:, None] / 2
    lo = np.where(ok[:, None], boxes[:, 2:] - half, centre)  # centre range that keeps the box inside
    hi = np.where(ok[:, None], boxes[:, :2] + half, centre)
    centre = np.clip(centre, np.minimum(lo, hi), np.maximum(lo, hi))
    return np.concatenate([centre - half, centre + half], 1).astype(np.float32)


def to_crop(points: np.ndarray, box, size: int) -> np.ndarray:
    """Frame pixels -> crop pixels (continuous coordinates, as ``crop_square`` maps them)."""
    return (np.asarray(points, np.float32) - np.asarray(box[:2], np.float32)) * (size / (box[2] - box[0]))


def to_frame(points: np.ndarray, box, size: int) -> np.ndarray:
    """Crop pixels -> frame pixels (the inverse of ``to_crop``)."""
    return np.asarray(points, np.float32) * ((box[2] - box[0]) / size) + np.asarray(box[:2], np.float32)


def crop_weight(size: int, feather: float = 0.04) -> np.ndarray:
    """(size, size) float32 weight: 1 inside, falling to 0 over ``feather`` of the side at the
    edges, so a pasted crop leaves no seam on the plate."""
    f = max(1.0, feather * size)
    ramp = np.clip((np.minimum(np.arange(size), np.arange(size)[::-1]) + 0.5) / f, 0, 1).astype(np.float32)
    return np.minimum(ramp[:, None], ramp[None, :])


def paste_back(
    crop: np.ndarray,
    box,
    plate: np.ndarray,
    scale: float = 1.0,
    feather: float = 0.04,
    weight: np.ndarray | None = None,
) -> np.ndarray:
    """The (S, S, C) ``crop`` of source box ``box`` placed into a copy of ``plate`` (the full
    frame, whose pixels are source pixels times ``scale``). ``weight``: an optional (S, S)
    0..1 map of where the crop counts (default: all of it, feathered at the edges)."""
    s = crop.shape[0]
    h, w = plate.shape[:2]
    bx = np.asarray(box, np.float64) * scale
    k = s / (bx[2] - bx[0])  # crop pixels per plate pixel
    # plate pixel centre (x + 0.5) lies at crop position (x + 0.5 - x0) * k, i.e. index that - 0.5
    m = np.float64([[k, 0, (0.5 - bx[0]) * k - 0.5], [0, k, (0.5 - bx[1]) * k - 0.5]])
    flags = cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR
    warped = cv2.warpAffine(
        crop.astype(np.float32), m, (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0
    )
    wt = crop_weight(s, feather) if weight is None else np.asarray(weight, np.float32) * crop_weight(s, feather)
    wt = cv2.warpAffine(wt, m, (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    if warped.ndim == 3:
        wt = wt[..., None]
    out = wt * warped.reshape(wt.shape[:2] + warped.shape[2:]) + (1 - wt) * plate.astype(np.float32)
    return np.clip(np.round(out), 0, 255).astype(plate.dtype) if plate.dtype == np.uint8 else out


__all__ = ["Room", "crop_weight", "follow_zoom_boxes", "paste_back", "to_crop", "to_frame"]


class Room:
    """Where a dancer-centred rendering goes back into the dancer's own room: the full-frame
    plate of a dancer folder (``prepare``'s background_full.png) and the median crop box, where
    the dancer usually stood. ``paste(frame)`` -> the frame at that box over the plate."""

    def __init__(self, plate: np.ndarray, box, scale: float):
        h, w = plate.shape[:2]
        self.plate = np.ascontiguousarray(plate[: h - h % 2, : w - w % 2])  # H.264 wants even sides
        self.box, self.scale = np.asarray(box, np.float64), float(scale)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the full frames."""
        return self.plate.shape[1], self.plate.shape[0]

    @classmethod
    def from_folder(cls, folder) -> "Room":
        from pathlib import Path
        from generator.contract.errors import InputError
        from generator.contract.inputs import inside_folder, read_image, read_json

        folder = Path(folder)
        meta_path = folder / "meta.json"
        if not folder.is_dir():
            raise InputError(folder, "not a dancer folder (not a folder)")
        if not meta_path.exists():
            raise InputError(folder, "not a dancer folder (no meta.json)")
        meta = read_json(meta_path, "dancer folder's meta.json")
        try:
            if not isinstance(meta, dict):
                raise TypeError
            boxes = np.asarray(meta["crop_boxes"], np.float64).reshape(-1, 4)
            scale = meta["background_full_scale"]
            if isinstance(scale, bool) or not isinstance(scale, (int, float)):
                raise TypeError
            scale = float(scale)
            name = meta["background_full"]
        except (ValueError, KeyError, TypeError):
            raise InputError(
                meta_path,
                "has no full-frame plate and crop boxes (prepare it again with this "
                "version of dance2video-train prepare)",
            ) from None
        if not len(boxes) or not np.isfinite(boxes).all() or not 0 < scale <= 1:
            raise InputError(meta_path, "crop_boxes must be finite and background_full_scale within (0, 1]")
        path = inside_folder(folder, name, "background_full", "full-frame plate")
        plate = read_image(path, cv2.IMREAD_COLOR)  # pixel limit checked on the header first
        return cls(cv2.cvtColor(plate, cv2.COLOR_BGR2RGB), np.median(boxes, 0), scale)

    def paste(self, frame: np.ndarray) -> np.ndarray:
        return paste_back(frame, self.box, self.plate, self.scale)
