"""A dancer folder in memory for training: frames, poses, masks, the room's plates, and the
stick-figure labels drawn when asked."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from generator.contract.errors import InputError
from generator.contract.inputs import inside_folder, read_image, read_json
from generator.contract.poses import PoseSequence
from renderer.exemplar import ExemplarBank
from renderer.labelmap import label_map


def read_meta(path: Path) -> dict:
    if not path.exists() and not path.is_symlink():
        return {}
    meta = read_json(path, "dancer folder's meta.json")  # a regular file, size and nesting bounded
    if not isinstance(meta, dict):
        raise InputError(path, f"must hold a JSON object, got {type(meta).__name__}")
    return meta


def clip_starts(meta: dict, n: int, path: Path) -> set[int]:
    """First frames of the clips in the folder (a pair never spans two clips)."""
    starts = meta.get("clip_starts", [0])
    if not isinstance(starts, list) or not all(
        isinstance(s, int) and not isinstance(s, bool) and 0 <= s < max(n, 1) for s in starts
    ):
        raise InputError(path, f"clip_starts must be a list of frame indices below {n}")
    return set(starts)


VAL_GAP_FRAMES = 4  # frames between the last trained and the first validation frame


class DancerFrames:
    """A dancer folder in memory at the training size: frames, poses and stick-figure labels."""

    def __init__(self, folder: str | Path, size: int, label_mode: str = "rgb", figure_dilate: int = 5):
        folder = Path(folder)
        for need in ("frames", "poses.npz"):
            if not (folder / need).exists():
                raise InputError(folder, f"not a dancer folder: {need} is missing")
        self.folder, self.size, self.label_mode = folder, size, label_mode
        poses = PoseSequence.load(folder / "poses.npz")
        paths = sorted((folder / "frames").glob("*.png")) + sorted((folder / "frames").glob("*.jpg"))
        # Each frame a regular file inside the folder (a symlink out of it or a FIFO is refused).
        paths = [inside_folder(folder, str(p.relative_to(folder)), "frames", "frame") for p in paths]
        if len(paths) != len(poses):
            raise InputError(folder, f"{len(paths)} frames but {len(poses)} poses")
        self.meta = read_meta(folder / "meta.json")
        scale = np.asarray([size / poses.size[0], size / poses.size[1]], np.float32)
        self.poses = poses.replace(keypoints=poses.keypoints * scale, size=(size, size))
        self.images = np.stack([self._read(p) for p in paths])
        self.masks = self._masks(folder / "masks", paths, figure_dilate)
        self.plates = self._plates(folder, len(paths))
        # Pairs (t-1, t) never straddle a cut between clips (meta "clip_starts", if given).
        starts = clip_starts(self.meta, len(poses), folder / "meta.json")
        self.pair_ends = np.array([t for t in range(1, len(poses)) if t not in starts])
        # With an exemplar bank, labels carry a bank frame warped onto each pose; a frame's
        # own neighbours (within bank_window frames) are never its exemplar in training.
        self.bank: ExemplarBank | None = None
        self.bank_window = 0
        self._background: np.ndarray | None = None

    def _read(self, path: Path) -> np.ndarray:
        img = read_image(path, cv2.IMREAD_COLOR)  # pixel limit checked on the header first
        if img.shape[:2] != (self.size, self.size):
            img = cv2.resize(img, (self.size, self.size), interpolation=cv2.INTER_AREA)
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    def _masks(self, folder: Path, frame_paths: list[Path], dilate: int) -> np.ndarray | None:
        """The dancer's dilated 0/1 masks (masks/NNNNNN.png beside frames/), or None without them."""
        if not folder.is_dir():
            return None
        kernel = np.ones((2 * dilate + 1,) * 2, np.uint8)
        out = np.zeros((len(frame_paths), self.size, self.size), np.uint8)
        for k, frame in enumerate(frame_paths):
            path = folder / (frame.stem + ".png")
            if not path.exists():
                raise InputError(path, "missing or unreadable mask (masks/ must hold one per frame)")
            path = inside_folder(self.folder, str(path.relative_to(self.folder)), "masks", "mask")
            m = read_image(path, cv2.IMREAD_GRAYSCALE)
            if m.shape != (self.size, self.size):
                m = cv2.resize(m, (self.size, self.size), interpolation=cv2.INTER_NEAREST)
            out[k] = cv2.dilate((m > 0).astype(np.uint8), kernel)
        return out

    def _plates(self, folder: Path, n: int) -> np.ndarray | None:
        """Each frame's own view of the room, (N, S, S, 3) uint8, when the crop moved (a zooming or
        following crop): the full-frame plate (background_full.png) seen through the frame's
        crop box. None for a fixed crop (one plate serves every frame)."""
        boxes, name = self.meta.get("crop_boxes"), self.meta.get("background_full")
        if self.meta.get("crop_mode") not in ("zoom", "follow") or not boxes or not name:
            return None
        path = inside_folder(folder, name, "background_full", "full-frame background plate")
        try:
            boxes = np.asarray(boxes, np.float32).reshape(n, 4)
            scale = self.meta.get("background_full_scale", 1.0)
            if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not 0 < scale <= 1:
                raise TypeError
            scale = float(scale)
        except (ValueError, TypeError):
            raise InputError(
                folder / "meta.json",
                f"crop_boxes must be {n} boxes of 4 numbers and background_full_scale a number within (0, 1]",
            ) from None
        if not np.isfinite(boxes).all():
            raise InputError(folder / "meta.json", "crop_boxes must be finite")
        full = read_image(path, cv2.IMREAD_COLOR)
        from renderer.detect.backends import crop_square

        full = cv2.cvtColor(full, cv2.COLOR_BGR2RGB)
        return np.stack([crop_square(full, b * scale, self.size)[0] for b in boxes])

    def plate_batch(self, idx: np.ndarray) -> torch.Tensor | None:
        """The plates of frame indices of any shape, (*idx.shape, 3, S, S) in [-1, 1], or None."""
        if self.plates is None:
            return None
        return torch.from_numpy(self.plates[idx]).movedim(-1, -3).float() / 127.5 - 1

    def part_masks(
        self,
        idx: np.ndarray,
        head: float = 0.09,
        hand: float = 0.05,
        poses: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> torch.Tensor:
        """(*idx.shape, 1, S, S) 0/1 discs on the head and hands, radius ``head`` / ``hand`` of the
        body height: the parts a viewer recognises a person by, a few % of the figure's pixels.
        ``poses``: (keypoints, confidence) of shape (*idx.shape, 21, ...) to use instead of the folder's."""
        from generator.contract.skeleton import J, body_scale

        if getattr(self, "_height", None) is None:
            self._height = body_scale(self.poses.keypoints, self.poses.confidence)
        height = self._height
        kp, cf = poses if poses is not None else (self.poses.keypoints[idx], self.poses.confidence[idx])
        kp, cf = kp.reshape(-1, *kp.shape[-2:]), cf.reshape(-1, cf.shape[-1])
        out = np.zeros((len(kp), self.size, self.size), np.uint8)
        for k in range(len(kp)):
            for names, r in ((("nose", "r_ear", "l_ear"), head), (("r_hand", "l_hand", "r_wrist", "l_wrist"), hand)):
                for n in names:
                    if cf[k, J[n]] > 0:
                        cv2.circle(out[k], tuple(int(round(v)) for v in kp[k, J[n]]), max(1, int(r * height)), 1, -1)
        return torch.from_numpy(out).reshape(*np.shape(idx), 1, self.size, self.size).float()

    def labels(self, idx: np.ndarray, views: np.ndarray | None = None) -> np.ndarray:
        """Label maps for frame indices of any shape, (*idx.shape, C, S, S) float32 in [-1, 1].
        Drawn when asked (a few ms each): held for the whole folder they would outweigh the frames.
        ``views``: (*idx.shape, 2, 3) maps of the frame (``random_view``): the stick figure is
        drawn from the moved pose, and the exemplar, warped onto the frame's own pose, is moved
        the same way (a mirrored frame then shows the mirrored exemplar, as it shows the mirrored
        dancer)."""
        flat_idx = np.ravel(idx)
        kp, cf = self.poses.keypoints[flat_idx], self.poses.confidence[flat_idx]
        flat_views = None if views is None else np.asarray(views).reshape(-1, 2, 3)
        size = (self.size,) * 2
        out = []
        for k, t in enumerate(flat_idx):
            moved = (kp[k], cf[k]) if flat_views is None else view_pose(kp[k], cf[k], flat_views[k])
            lab = label_map(*moved, size, self.label_mode)
            if self.bank is not None:
                warp = self.bank.warp(kp[k], cf[k], exclude=int(t), window=self.bank_window)
                if flat_views is not None:  # all four channels in one warp, channels last
                    warp = cv2.warpAffine(
                        np.ascontiguousarray(warp.transpose(1, 2, 0)),
                        flat_views[k],
                        size,
                        flags=cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT,
                        borderValue=(-1.0,) * 4,
                    ).transpose(2, 0, 1)
                lab = np.concatenate([lab, warp])
            out.append(lab)
        return np.stack(out).reshape(*np.shape(idx), *out[0].shape)

    def person_mask(self, t: int) -> np.ndarray:
        """(S, S) bool: where the dancer is in frame t: masks/ as prepare wrote it (not dilated),
        else where the frame differs from the empty room."""
        path = self.folder / "masks" / f"{t:06d}.png"
        m = (
            read_image(inside_folder(self.folder, f"masks/{t:06d}.png", "masks", "mask"), cv2.IMREAD_GRAYSCALE)
            if path.exists()
            else None
        )
        if m is not None:
            return cv2.resize(m, (self.size, self.size), interpolation=cv2.INTER_NEAREST) > 127
        room = self.plates[t] if self.plates is not None else self.background()
        diff = np.abs(self.images[t].astype(np.int16) - room).max(-1) > 30
        return cv2.morphologyEx(diff.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)) > 0

    def build_bank(self, count: int, candidates: np.ndarray, window: int) -> ExemplarBank:
        """Choose ``count`` exemplars among ``candidates`` (training frames) and use them in labels."""
        self.bank = ExemplarBank.choose(
            self.images,
            self.person_mask,
            self.poses.keypoints,
            self.poses.confidence,
            count,
            candidates=np.asarray(candidates),
        )
        self.bank_window = window
        return self.bank

    def background(self) -> np.ndarray:
        """The empty room, (S, S, 3) uint8 RGB: background.png, else the per-pixel median of
        frames spread over the folder (the dancer moves, the room does not). Made once."""
        if self._background is None:
            path = self.folder / "background.png"
            if path.exists():
                self._background = self._read(inside_folder(self.folder, "background.png", "background", "plate"))
            else:
                pick = np.linspace(0, len(self.images) - 1, min(len(self.images), 101)).astype(int)
                self._background = np.median(self.images[pick], axis=0).astype(np.uint8)
        return self._background

    def split(self, val_fraction: float) -> tuple[np.ndarray, np.ndarray]:
        """Pair ends for training and consecutive frame indices held out for validation. The
        VAL_GAP_FRAMES frames just before the validation ones are in neither: a frame's
        neighbours are near copies of it, and training on them would score memory as skill."""
        n_val = int(round(len(self.images) * val_fraction))
        first_val = len(self.images) - n_val
        last_train = first_val - VAL_GAP_FRAMES if n_val else first_val
        return self.pair_ends[self.pair_ends < last_train], np.arange(first_val, len(self.images))

    def batch(self, ends: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """(labels, images), each (B, 2, C, S, S) in [-1, 1], for pairs ending at ``ends``."""
        idx = np.stack([ends - 1, ends], 1)
        images = torch.from_numpy(self.images[idx]).permute(0, 1, 4, 2, 3).float() / 127.5 - 1
        return torch.from_numpy(self.labels(idx)), images


def random_view(rng: np.random.Generator, size: int, strength: float) -> tuple[np.ndarray, bool]:
    """A random 2x3 map of the frame (zoom up to 8 %, turn up to 4 degrees, shift up to 5 % of
    the side, all times ``strength``) and whether it mirrors: more poses and places than a
    few hundred frames of one clip show, so the renderer learns the body, not the frames."""
    flip = bool(rng.random() < 0.5)
    zoom = 1 + 0.08 * strength * rng.uniform(-1, 1)
    turn = 4.0 * strength * rng.uniform(-1, 1)
    shift = 0.05 * strength * size * rng.uniform(-1, 1, 2)
    m = cv2.getRotationMatrix2D(((size - 1) / 2, (size - 1) / 2), turn, zoom)
    m[:, 2] += shift
    if flip:  # mirror first: x -> size - 1 - x
        m = m @ np.array([[-1, 0, size - 1], [0, 1, 0], [0, 0, 1]], np.float64)
    return m, flip


def view_pose(keypoints: np.ndarray, confidence: np.ndarray, view: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A pose seen through a view map: moved, and with its sides swapped where the map mirrors."""
    from generator.contract.skeleton import MIRROR

    kp, cf = np.asarray(keypoints, np.float32), np.asarray(confidence, np.float32)
    if np.linalg.det(view[:, :2]) < 0:
        kp, cf = kp[list(MIRROR)], cf[list(MIRROR)]
    return kp @ view[:, :2].T.astype(np.float32) + view[:, 2].astype(np.float32), cf


def view_pair(data: "DancerFrames", ends: np.ndarray, rng: np.random.Generator | None, strength: float) -> dict:
    """The pairs ending at ``ends``, each seen through one random view (``random_view``): the view
    maps (B, 2, 2, 3), one a frame; images and plates (B, 2, S, S, 3) uint8, masks (or None),
    keypoints and confidence (sides swapped where mirrored). A folder with one plate for all
    frames gets it moved with each view, so the room behind the dancer moves with the picture.
    Pixels from outside the frame take the nearest edge pixel. ``strength`` 0: the pairs as they
    are, views None (and plates None for a folder with one plate: the network's own plate)."""
    idx = np.stack([ends - 1, ends], 1)
    if not strength:
        return {
            "images": data.images[idx],
            "plates": None if data.plates is None else data.plates[idx],
            "keypoints": data.poses.keypoints[idx],
            "confidence": data.poses.confidence[idx],
            "masks": None if data.masks is None else data.masks[idx],
            "views": None,
        }
    room = (
        data.plates[idx]
        if data.plates is not None
        else np.broadcast_to(data.background(), (*idx.shape, *data.images.shape[1:]))
    )
    out = {
        "images": data.images[idx].copy(),
        "plates": np.array(room),
        "keypoints": data.poses.keypoints[idx].copy(),
        "confidence": data.poses.confidence[idx].copy(),
        "masks": None if data.masks is None else data.masks[idx].copy(),
        "views": np.zeros((*idx.shape, 2, 3)),
    }
    s = data.size
    for b in range(len(ends)):
        m, _ = random_view(rng, s, strength)
        out["views"][b] = m
        for f in range(2):
            out["keypoints"][b, f], out["confidence"][b, f] = view_pose(
                out["keypoints"][b, f], out["confidence"][b, f], m
            )
            for key, interp in (
                ("images", cv2.INTER_LINEAR),
                ("plates", cv2.INTER_LINEAR),
                ("masks", cv2.INTER_NEAREST),
            ):
                if out[key] is not None:
                    out[key][b, f] = cv2.warpAffine(
                        out[key][b, f], m, (s, s), flags=interp, borderMode=cv2.BORDER_REPLICATE
                    )
    return out


def resize_to(x: torch.Tensor, size: int) -> torch.Tensor:
    return x if x.shape[-1] == size else F.interpolate(x, size=(size, size), mode="area")
