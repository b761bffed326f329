"""A dancer folder from a real video: ``prepare_dancer(video, out_dir)``.

Pass 1 decodes the video and follows one dancer (``renderer.detect.tracking``) with a pose
backend (MediaPipe, or an OpenPose JSON folder). Then short detection gaps are filled, long
gaps and poor poses are left out. Pass 1b follows the camera's own motion and moves the poses
into its reference view (``renderer.detect.camera``: a drifting or shaking camera is held
still). Then jitter is smoothed and the crop boxes are chosen (zooming with the dancer by
default). Pass 2 decodes again and writes the stabilised, cropped frames, the poses in the
crop's pixels, person masks when the backend gives them, and background plates (the median of
the frames with the dancer masked out).
The folder appears only when complete.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter1d

from generator.contract.errors import InputError

from generator.contract.files import atomic_path
from generator.contract.poses import PoseSequence
from generator.contract.skeleton import body_scale
from renderer.video import read_video, video_info

from renderer.crop import follow_zoom_boxes
from renderer.detect import camera
from renderer.detect.camera import background_plate
from renderer.detect.tracking import FILLED, OK, TrackConfig, interpolate_gaps, label_frames, smooth_track, track_video
from renderer.detect.backends import MASK_SIZE, Person, PoseBackend, crop_square, make_backend, pose_box

STILL_IMAGE_FORMATS = ("image2", "png_pipe", "jpeg_pipe", "bmp_pipe", "webp_pipe", "tiff_pipe", "gif")


@dataclass
class PrepareConfig:
    size: int = 256  # output frames are size x size
    max_gap: int = 16  # missing runs up to this many frames are interpolated (~0.6 s)
    min_core_joints: int = 11  # of the 15 body joints; fewer: a poor pose, left out
    crop_margin: float = 1.15  # crop side = this times the dancer's largest extent
    crop_mode: str = "zoom"  # zoom (follows and zooms) | fixed | follow | auto (fixed or follow)
    follow_sigma_s: float = 0.5  # how slowly a following crop moves (Gaussian, seconds)
    zoom_sigma_s: float = 1.0  # how slowly a zooming crop changes its size (seconds)
    full_plate_side: int = 640  # the full-frame plate's longer side (for paste-back), pixels
    euro_min_cutoff: float = 1.0  # One Euro filter: cutoff of a still joint, Hz
    euro_beta: float = 6.0  # cutoff rise per body height per second of speed
    euro_d_cutoff: float = 4.0  # cutoff of the speed estimate, Hz
    background_frames: int = 60
    stabilise: bool = True  # hold a drifting or shaking camera still (renderer.detect.camera)
    max_frames: int | None = None
    track: TrackConfig = field(default_factory=TrackConfig)


def check_video(path: Path) -> dict:
    """video_info, refusing still images (which FFmpeg opens as one-frame videos)."""
    import av

    info = video_info(path)
    try:
        with av.open(str(path)) as c:
            fmt = c.format.name
    except (av.error.FFmpegError, OSError, ValueError):
        raise InputError(path, "not a readable video file") from None
    if any(f in fmt.split(",") for f in STILL_IMAGE_FORMATS) or fmt.endswith("_pipe"):
        raise InputError(path, f"is a still image ({fmt}), not a video")
    return info


def _check_output(out_dir: Path) -> None:
    """Refuse an output that is a file or a foreign folder, before any work; make the folders
    above it (``-o dancers/me`` in a fresh checkout), as a training run makes its run folder."""
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(out_dir, "exists and is not a folder")
    try:
        out_dir.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(out_dir, f"cannot make its folder ({err.strerror})") from None
    if out_dir.is_dir() and any(out_dir.iterdir()) and not (out_dir / "meta.json").is_file():
        raise InputError(out_dir, "exists, is not empty and is not a dancer folder; choose another -o")


# --- pass 1: find the dancer in every frame -----------------------------------------------

# --- the crop --------------------------------------------------------------------------


def dancer_boxes(kp: np.ndarray, cf: np.ndarray, kept: np.ndarray, min_conf: float) -> np.ndarray:
    """Per-frame (T, 4) box of the joints, grown for the head top and the feet; NaN where not kept."""
    boxes = np.full((len(kp), 4), np.nan, np.float32)
    for t in np.flatnonzero(kept):
        b = pose_box(kp[t], cf[t], min_conf)
        if b is not None:
            h = b[3] - b[1]
            boxes[t] = (b[0] - 0.05 * h, b[1] - 0.12 * h, b[2] + 0.05 * h, b[3] + 0.04 * h)
    return boxes


def crop_boxes(boxes: np.ndarray, kept: np.ndarray, fps: float, cfg: PrepareConfig) -> tuple[np.ndarray, str]:
    """(T, 4) square crop boxes in source pixels, and the mode used ('fixed' or 'follow')."""
    ok = kept & np.isfinite(boxes).all(1)
    if cfg.crop_mode == "zoom":
        return follow_zoom_boxes(boxes, ok, fps, cfg.crop_margin, cfg.follow_sigma_s, cfg.zoom_sigma_s), "zoom"
    b = boxes[ok]
    union = (
        np.percentile(b[:, 0], 2),
        np.percentile(b[:, 1], 2),
        np.percentile(b[:, 2], 98),
        np.percentile(b[:, 3], 98),
    )
    union_side = max(union[2] - union[0], union[3] - union[1]) * cfg.crop_margin
    frame_side = np.percentile(np.maximum(b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]), 98) * cfg.crop_margin
    mode = cfg.crop_mode if cfg.crop_mode != "auto" else ("follow" if union_side > 1.5 * frame_side else "fixed")
    if mode not in ("fixed", "follow"):
        raise InputError(None, f"crop mode must be zoom, fixed, follow or auto, got {cfg.crop_mode!r}")
    if mode == "fixed":
        cx, cy, side = (union[0] + union[2]) / 2, (union[1] + union[3]) / 2, union_side
        centres = np.tile([cx, cy], (len(boxes), 1))
    else:
        side = frame_side
        t = np.arange(len(boxes))
        c = (b[:, :2] + b[:, 2:]) / 2
        centres = np.stack([np.interp(t, np.flatnonzero(ok), c[:, i]) for i in range(2)], 1)
        centres = gaussian_filter1d(centres, cfg.follow_sigma_s * fps, axis=0, mode="nearest")
        # smoothing lags a fast dancer: shift the box just enough to keep her inside it
        lo, hi = boxes[:, 2:] - side / 2, boxes[:, :2] + side / 2
        centres = np.where(ok[:, None], np.clip(centres, np.minimum(lo, hi), np.maximum(lo, hi)), centres)
    half = side / 2
    return np.concatenate([centres - half, centres + half], 1).astype(np.float32), mode


def _counted(frames, stage: str, total: int, progress: bool):
    """``frames`` passed through, with a bar on a terminal and elsewhere (a log, a script) a
    line every few seconds: stage, percent, time left (``renderer.app.progress``)."""
    from renderer.app.progress import Progress

    with Progress("dance2video-train prepare", quiet=not progress) as p:
        p.stage(stage, total=total)
        for frame in frames:
            yield frame
            p.update(1)


# --- pass 1b: the camera's own motion ---------------------------------------------------------


def camera_pass(video: Path, cfg: PrepareConfig, kept, kp, cf, people, progress: bool) -> tuple[np.ndarray, dict]:
    """Decode again, small and grey, and find each kept frame's camera map (reference -> source
    pixels; ``renderer.detect.camera``) with the dancer masked out. (T, 2, 3), identity where
    not kept or with the camera still."""
    from renderer.detect.backends import person_mask

    warps = camera.identity(len(kept))
    frames, hidden, scale = [], [], None
    bar = _counted(read_video(video, cfg.max_frames), "camera motion", len(kept), progress)
    for t, frame in enumerate(bar):
        if t >= len(kept) or not kept[t]:
            continue
        scale = scale or camera.ANALYSIS_SIDE / max(frame.shape[:2])
        h, w = round(frame.shape[0] * scale), round(frame.shape[1] * scale)
        frames.append(cv2.cvtColor(cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2GRAY))
        m = person_mask(Person(kp[t], cf[t]), (h, w), dilate=0.1, scale=scale)
        if people[t] is not None:
            m |= person_mask(people[t], (h, w), dilate=0.06, scale=scale)
        hidden.append(m.astype(bool))
    found, info = camera.camera_motion(np.stack(frames), np.stack(hidden), scale)
    warps[np.flatnonzero(kept)[: len(found)]] = found
    return warps, info


# --- pass 2: write the folder ------------------------------------------------------------


def _mask_in_crop(person: Person | None, box, size: int, warp: np.ndarray | None = None) -> np.ndarray | None:
    """The backend's person mask warped into the crop (uint8 0/255), if it gave one; ``warp``:
    the frame's camera map (reference -> source), the crop box being in the reference view."""
    if person is None or person.mask is None:
        return None
    mx0, my0, mx1, my1 = person.mask_box
    s_m = (mx1 - mx0) / MASK_SIZE
    s_c = size / max(box[2] - box[0], 1e-6)
    mask_to_src = np.array([[s_m, 0, mx0], [0, s_m, my0], [0, 0, 1]], np.float64)
    src_to_ref = np.eye(3)
    if warp is not None:
        src_to_ref[:2] = cv2.invertAffineTransform(warp.astype(np.float64))
    ref_to_crop = np.array([[s_c, 0, -box[0] * s_c], [0, s_c, -box[1] * s_c], [0, 0, 1]], np.float64)
    m = (ref_to_crop @ src_to_ref @ mask_to_src)[:2].astype(np.float32)
    warped = cv2.warpAffine(person.mask, m, (size, size), flags=cv2.INTER_LINEAR, borderValue=0)
    return np.where(warped > 0.5, 255, 0).astype(np.uint8)


def _skeleton_mask(kp: np.ndarray, cf: np.ndarray, size: int) -> np.ndarray:
    from renderer.detect.backends import person_mask

    return person_mask(Person(kp, cf), (size, size), dilate=0.05, limb_width=0.12).astype(np.uint8) * 255


def write_frames(
    tmp: Path,
    video: Path,
    cfg: PrepareConfig,
    kept,
    boxes,
    kp,
    cf,
    people,
    labels,
    progress: bool,
    warps: np.ndarray | None = None,
):
    """Pass 2: decode again, write frames/ (and masks/) and background.png into ``tmp``.
    ``kp`` and ``boxes`` are in the reference view of the camera (``warps``, reference ->
    source pixels, one a source frame; None: a still camera): each frame is resampled into it
    first. Returns the poses in the crop's pixels, their confidences, the plate's coverage,
    and whether masks were written."""
    src_index = np.flatnonzero(kept)
    S = cfg.size
    bg_pick = set(
        src_index[
            np.linspace(0, len(src_index) - 1, min(cfg.background_frames, len(src_index))).round().astype(int)
        ].tolist()
    )
    out_kp = np.zeros((len(src_index), 21, 2), np.float32)
    out_cf = cf[src_index].copy()
    has_masks = all(people[t] is not None and people[t].mask is not None for t in src_index if labels[t] == OK)
    crops, hidden, last_mask = [], [], None
    fulls, full_hidden, full_scale = [], [], None
    grow = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * max(1, S // 40) + 1,) * 2)
    (tmp / "frames").mkdir(parents=True)
    if has_masks:
        (tmp / "masks").mkdir()
    k = 0
    bar = _counted(read_video(video, cfg.max_frames), "writing frames", len(kept), progress)
    for t, frame in enumerate(bar):
        if t >= len(kept) or not kept[t]:
            continue
        warp = None if warps is None else warps[t]
        if warp is not None:
            frame = camera.stabilise(frame, warp)
        box = boxes[t]
        crop, scale = crop_square(frame, box, S)
        out_kp[k] = np.where((cf[t] > 0)[:, None], (kp[t] - box[:2]) * scale, 0)
        cv2.imwrite(
            str(tmp / "frames" / f"{k:06d}.png"),
            cv2.cvtColor(crop, cv2.COLOR_RGB2BGR),
            [cv2.IMWRITE_PNG_COMPRESSION, 3],
        )
        mask = None
        if has_masks:
            mask = _mask_in_crop(people[t], box, S, warp)
            if mask is None:  # a filled frame has no detector output: its neighbour's mask
                mask = last_mask if last_mask is not None else _skeleton_mask(out_kp[k], out_cf[k], S)
            last_mask = mask
            cv2.imwrite(str(tmp / "masks" / f"{k:06d}.png"), mask)
        if t in bg_pick:
            # the room in the source frame's own coordinates (downscaled): pasting back and judging
            full_scale = full_scale or min(1.0, cfg.full_plate_side / max(frame.shape[:2]))
            fh, fw = round(frame.shape[0] * full_scale), round(frame.shape[1] * full_scale)
            fulls.append(cv2.resize(frame, (fw, fh), interpolation=cv2.INTER_AREA))
            from renderer.detect.backends import person_mask

            fm = person_mask(Person(kp[t], cf[t]), (fh, fw), dilate=0.05, scale=full_scale)
            if people[t] is not None:  # its mask is in the source view
                seg = person_mask(people[t], (fh, fw), dilate=0.04, scale=full_scale).astype(np.uint8)
                if warp is not None:
                    seg = camera.stabilise(seg, camera.scaled(warp, full_scale), cv2.BORDER_CONSTANT, cv2.INTER_NEAREST)
                fm |= seg.astype(fm.dtype)
            full_hidden.append(fm.astype(np.uint8))
            crops.append(crop)
            skeleton = _skeleton_mask(out_kp[k], out_cf[k], S)  # also where segmentation misses limbs
            hidden.append(skeleton if mask is None else np.maximum(cv2.dilate(mask, grow), skeleton))
        k += 1
    if k != len(src_index):
        raise InputError(video, f"decoded {k} of {len(src_index)} frames on the second pass")
    full_plate, full_coverage = background_plate(fulls, full_hidden)
    cv2.imwrite(str(tmp / "background_full.png"), cv2.cvtColor(full_plate, cv2.COLOR_RGB2BGR))
    if cfg.crop_mode in ("zoom", "follow") or len(set(map(tuple, boxes[kept].round(2).tolist()))) > 1:
        # a moving crop: its room is the full plate seen through the median box
        plate, _ = crop_square(full_plate, np.median(boxes[kept], 0) * full_scale, S)
        coverage = full_coverage
    else:
        plate, coverage = background_plate(crops, hidden)
    cv2.imwrite(str(tmp / "background.png"), cv2.cvtColor(plate, cv2.COLOR_RGB2BGR))
    return out_kp, out_cf, coverage, has_masks, full_scale


def prepare_dancer(
    video: str | os.PathLike,
    out_dir: str | os.PathLike,
    openpose_json: str | os.PathLike | None = None,
    config: PrepareConfig | None = None,
    backend: PoseBackend | None = None,
    progress: bool = True,
) -> dict:
    """Write a dancer folder (frames/, poses.npz, meta.json, background.png [, masks/])
    from ``video``; returns its meta. ``InputError`` for unusable input, leaving nothing."""
    cfg = config or PrepareConfig()
    video, out_dir = Path(video), Path(out_dir)
    if cfg.size < 16:
        raise InputError(None, f"--size must be at least 16 pixels, got {cfg.size}")
    _check_output(out_dir)
    info = check_video(video)
    fps = info["fps"]
    start = time.perf_counter()
    own_backend = backend is None
    backend = make_backend(openpose_json) if own_backend else backend
    try:
        total = min(info["frames"], cfg.max_frames) if cfg.max_frames else info["frames"]
        kp, cf, found, people, src_size, stats = track_video(
            video,
            backend,
            cfg.track,
            cfg.max_frames,
            progress,
            counted=lambda frames: _counted(frames, "finding the dancer", total, progress),
        )
    finally:
        if own_backend:
            backend.close()
    t_track = time.perf_counter() - start
    tc = cfg.track
    cf = np.where(cf >= tc.min_confidence, cf, 0).astype(np.float32)
    kp = np.where((cf > 0)[..., None], kp, 0).astype(np.float32)
    kp, cf = interpolate_gaps(kp, cf, cfg.max_gap, tc.min_confidence)
    kp = np.where((cf > 0)[..., None], kp, 0).astype(np.float32)
    labels = label_frames(found, cf, cfg.max_gap, tc.min_confidence, cfg.min_core_joints)
    kept = (labels == OK) | (labels == FILLED)
    if not kept.any():
        raise InputError(
            video,
            f"no frame has a usable dancer pose ({int(found.sum())} of {len(found)} frames "
            f"had a person, none with {cfg.min_core_joints}+ body joints)",
        )
    warps, camera_info = None, {"camera": "not stabilised"}
    if cfg.stabilise and kept.sum() > 1:  # poses, boxes and frames go to the camera's reference view
        warps, camera_info = camera_pass(video, cfg, kept, kp, cf, people, progress)
        if camera_info["camera"] == "fixed":
            warps = None
        else:
            for t in np.flatnonzero(kept):
                kp[t] = np.where((cf[t] > 0)[:, None], camera.to_reference(kp[t], warps[t]), 0)
    kp = smooth_track(
        kp, cf, kept, fps, body_scale(kp[kept], cf[kept]), cfg.euro_min_cutoff, cfg.euro_beta, cfg.euro_d_cutoff
    )
    boxes, mode = crop_boxes(dancer_boxes(kp, cf, kept, tc.min_confidence), kept, fps, cfg)

    src_index = np.flatnonzero(kept)
    S = cfg.size
    with atomic_path(out_dir, suffix="") as tmp:
        out_kp, out_cf, coverage, has_masks, full_scale = write_frames(
            tmp, video, cfg, kept, boxes, kp, cf, people, labels, progress, warps
        )
        counts = {lab: int((labels == lab).sum()) for lab in ("ok", "filled", "poor_pose", "long_gap", "no_person")}
        meta = {
            "source": str(video),
            "fps": fps,
            "size": [S, S],
            "source_size": list(src_size),
            "crop_box": [round(float(v), 2) for v in np.median(boxes[kept], 0)],
            "crop_mode": mode,
            "crop_boxes": boxes[kept].round(2).tolist(),  # one a kept frame, source pixels (camera's reference view)
            **camera_info,  # camera: fixed | stabilised | not stabilised; how far it moved
            "camera_maps": None if warps is None else warps[kept].round(5).tolist(),  # reference -> source pixels
            "background_full": "background_full.png",
            "background_full_scale": round(float(full_scale), 6),
            "backend": backend.name,
            "frames_total": len(found),
            "frames_kept": int(kept.sum()),
            "frames_filled": counts["filled"],
            "frames_left_out": {k2: v for k2, v in counts.items() if k2 not in ("ok", "filled")},
            "source_frames": src_index.tolist(),
            "segments": _kept_segments(src_index),  # runs of frames consecutive in the video
            "clip_starts": [a for a, _ in _kept_segments(src_index)],  # the renderer pairs no frames across
            "background": "background.png",
            "background_coverage": round(coverage, 4),
            "masks": "masks" if has_masks else None,
            "tracking": stats,
            "seconds": {"tracking": round(t_track, 2), "total": None},
            "config": asdict(cfg),
        }
        PoseSequence(
            out_kp, out_cf, fps, (S, S), meta={"source": str(video), "source_frames": src_index.tolist()}
        ).save(tmp / "poses.npz")
        meta["seconds"]["total"] = round(time.perf_counter() - start, 2)
        (tmp / "meta.json").write_text(json.dumps(meta, indent=1))
    return meta


def _kept_segments(src_index: np.ndarray) -> list[list[int]]:
    """Runs [a, b) of output frames that were consecutive in the source video."""
    if len(src_index) == 0:
        return []
    breaks = np.flatnonzero(np.diff(src_index) != 1) + 1
    edges = [0, *breaks.tolist(), len(src_index)]
    return [[a, b] for a, b in zip(edges[:-1], edges[1:])]
