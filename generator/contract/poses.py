"""``PoseSequence``: 21-joint 2D poses over time, the pose ``.npz`` contract, OpenPose JSON
folders, resampling, gap filling and smoothing."""

from __future__ import annotations

import json
import os
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from generator.contract import skeleton
from generator.contract.errors import InputError
from generator.contract.files import atomic_path
from generator.contract.skeleton import JOINTS, N_JOINTS

MAX_FRAMES = 10 * 60 * 60 * 120  # ten hours at 120 fps: a bound against hostile headers
MAX_SIZE = 1 << 14  # widest/tallest frame a pose may claim (canvases are drawn at this size)
MAX_NPZ_MEMBER = 1 << 30  # bytes one array of an .npz may decompress to
MAX_NPZ_MEMBERS = 64  # arrays in one .npz (a pose file has 7)
MAX_NPZ_TOTAL = 1 << 30  # bytes all arrays of an .npz may decompress to together
NPZ_RATIO_FREE = 32 << 20  # above this total, the arrays may be at most NPZ_MAX_RATIO x the file
NPZ_MAX_RATIO = 20  # (float pose data compresses ~1.1-4x; a bomb ~1000x)
MAX_COORD = 1e5  # pixels: farther than this from the frame is a broken file
MIN_FPS, MAX_FPS = 1.0, 1000.0
MAX_JSON_BYTES = 16 << 20  # one OpenPose frame file


def read_npz(path: str | os.PathLike, what: str = "pose .npz") -> dict[str, np.ndarray]:
    """All arrays of an .npz, checked BEFORE allocating: zip members, declared shapes and
    sizes must fit the bytes really there (no pickles, no zip bombs, no (10**9, ...) headers)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            if f.read(2) != b"PK":
                raise InputError(path, f"not a readable {what} file (not a zip archive)")
        arrays = {}
        with zipfile.ZipFile(path) as z:
            members = [i for i in z.infolist() if i.filename.endswith(".npy")]
            if len(members) > MAX_NPZ_MEMBERS:
                raise InputError(path, f"holds {len(members)} arrays (at most {MAX_NPZ_MEMBERS})")
            # The sum, not only each member: 40 members of 63 MB each took 2.8 GB from 2.6 MB.
            total = sum(i.file_size for i in members)
            packed = max(path.stat().st_size, 1)
            if total > MAX_NPZ_TOTAL or (total > NPZ_RATIO_FREE and total > NPZ_MAX_RATIO * packed):
                raise InputError(path, f"its arrays would decompress to {total} bytes from a {packed}-byte file")
            for info in members:
                if info.file_size > MAX_NPZ_MEMBER or (
                    info.file_size > 64 << 20 and info.file_size > 200 * max(info.compress_size, 1)
                ):
                    raise InputError(path, f"{info.filename} would decompress to {info.file_size} bytes")
                with z.open(info) as member:
                    version = np.lib.format.read_magic(member)
                    header = (
                        np.lib.format.read_array_header_1_0
                        if version == (1, 0)
                        else np.lib.format.read_array_header_2_0
                    )(member, max_header_size=10000)
                    shape, _, dtype = header
                    if dtype.hasobject:
                        raise InputError(path, f"{info.filename} holds Python objects (pickles are not read)")
                    if int(np.prod(shape, dtype=object)) * dtype.itemsize > info.file_size:
                        raise InputError(
                            path, f"{info.filename} declares shape {shape}, more than its {info.file_size} bytes hold"
                        )
                with z.open(info) as member:
                    arrays[info.filename[:-4]] = np.lib.format.read_array(member, allow_pickle=False)
        return arrays
    except InputError:
        raise
    except (
        OSError,
        ValueError,
        zipfile.BadZipFile,
        zlib.error,
        EOFError,
        KeyError,
        TypeError,
        OverflowError,
        MemoryError,
        NotImplementedError,
    ) as err:
        raise InputError(path, f"not a readable {what} file ({type(err).__name__}: {err})") from None


@dataclass
class PoseSequence:
    keypoints: np.ndarray  # (T, 21, 2) float32 pixels, x right, y down
    confidence: np.ndarray  # (T, 21) float32 in [0, 1], 0 = missing
    fps: float = 30.0
    size: tuple[int, int] = (256, 256)  # (width, height)
    style: str | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.keypoints = np.asarray(self.keypoints, np.float32)
        if self.confidence is None:
            self.confidence = np.ones(self.keypoints.shape[:2], np.float32)
        self.confidence = np.asarray(self.confidence, np.float32)
        self.size = (int(self.size[0]), int(self.size[1]))
        self.fps = float(self.fps)

    # --- checks ---------------------------------------------------------------------
    def validate(self, source: str | os.PathLike | None = None) -> "PoseSequence":
        """Raise ``InputError`` naming the problem; return self when all is well."""
        kp, cf = self.keypoints, self.confidence
        if kp.ndim != 3 or kp.shape[2] != 2:
            raise InputError(source, f"keypoints must have shape (T, {N_JOINTS}, 2), got {kp.shape}")
        if kp.shape[1] != N_JOINTS:
            raise InputError(source, f"keypoints have {kp.shape[1]} joints, expected {N_JOINTS}")
        if kp.shape[0] == 0:
            raise InputError(source, "pose sequence is empty (0 frames)")
        if cf.shape != kp.shape[:2]:
            raise InputError(source, f"confidence must have shape {kp.shape[:2]}, got {cf.shape}")
        if not np.isfinite(kp).all():
            bad = int((~np.isfinite(kp)).any(-1).any(-1).sum())
            raise InputError(source, f"keypoints contain NaN or infinite values in {bad} frame(s)")
        if np.abs(kp).max() > MAX_COORD:
            raise InputError(source, f"keypoints reach {float(np.abs(kp).max()):.3g} px (at most {MAX_COORD:g})")
        if not np.isfinite(cf).all() or cf.min() < 0 or cf.max() > 1:
            raise InputError(source, "confidence must be finite and within [0, 1]")
        if not cf.any():
            raise InputError(source, "no joint is present in any frame (all confidences are 0)")
        if not (np.isfinite(self.fps) and MIN_FPS <= self.fps <= MAX_FPS):
            raise InputError(source, f"fps must be positive, got {self.fps}; the range is {MIN_FPS:g} to {MAX_FPS:g}")
        if not (0 < self.size[0] <= MAX_SIZE and 0 < self.size[1] <= MAX_SIZE):
            raise InputError(source, f"size must be positive (width, height) of at most {MAX_SIZE}, got {self.size}")
        return self

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])

    @property
    def duration(self) -> float:
        return len(self) / self.fps

    # --- files ----------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> None:
        self.validate()
        arrays = dict(
            keypoints=self.keypoints,
            confidence=self.confidence,
            fps=np.float64(self.fps),
            size=np.asarray(self.size, np.int64),
            joints=np.asarray(JOINTS),
            meta=np.asarray(json.dumps(self.meta)),
        )
        if self.style is not None:
            arrays["style"] = np.asarray(self.style)
        with atomic_path(path, suffix=".npz") as tmp:
            np.savez_compressed(tmp, **arrays)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "PoseSequence":
        path = Path(path)
        if not path.is_file():
            raise InputError(path, "pose file not found")
        z = read_npz(path)
        try:
            if "keypoints" not in z:
                raise InputError(path, "not a pose file: no 'keypoints' array")
            kp = z["keypoints"]
            if kp.ndim != 3 or kp.shape[0] > MAX_FRAMES or kp.dtype.kind not in "fiu":
                raise InputError(
                    path, f"keypoints must be numbers of shape (T, {N_JOINTS}, 2), got {kp.dtype} {kp.shape}"
                )
            cf = z["confidence"] if "confidence" in z else np.ones(kp.shape[:2], np.float32)
            if cf.dtype.kind not in "fiub":
                raise InputError(path, f"confidence must be numbers, got {cf.dtype}")
            fps = float(z["fps"]) if "fps" in z else 30.0
            if "size" in z and (z["size"].dtype.kind not in "iu" or z["size"].size != 2):
                raise InputError(
                    path, f"size must be two integers (width, height), got {z['size'].dtype} {z['size'].shape}"
                )
            size = tuple(int(v) for v in z["size"]) if "size" in z else (256, 256)
            if "joints" in z and tuple(str(j) for j in z["joints"]) != JOINTS:
                raise InputError(path, "joint names differ from the 21-joint skeleton of the contract")
            style = str(z["style"]) if "style" in z else None
            meta = json.loads(str(z["meta"])) if "meta" in z else {}
        except InputError:
            raise
        except (ValueError, KeyError, TypeError, OverflowError, RecursionError) as err:
            raise InputError(path, f"not a readable pose .npz file ({type(err).__name__}: {err})") from None
        if len(size) != 2:
            raise InputError(path, f"size must be (width, height), got {size}")
        if kp.dtype.kind in "iu" and kp.size and np.abs(kp).max() > MAX_COORD:  # before float32 rounds it
            raise InputError(path, f"keypoints reach {int(np.abs(kp).max())} px (at most {MAX_COORD:g})")
        try:
            seq = cls(
                kp.astype(np.float32),
                np.asarray(cf, np.float32),
                fps,
                size,
                style,
                meta if isinstance(meta, dict) else {},
            )
        except (ValueError, TypeError) as err:
            raise InputError(path, f"pose arrays are malformed ({err})") from None
        return seq.validate(path)

    @classmethod
    def from_openpose_json(
        cls, folder: str | os.PathLike, fps: float = 30.0, size: tuple[int, int] | None = None
    ) -> "PoseSequence":
        """Read an OpenPose output folder (one ``*_keypoints.json`` a frame, BODY_25).

        Several people in a frame: the one with the highest summed confidence is kept
        (tracking across frames is the job of ``train.data.prepare``).
        """
        folder = Path(folder)
        if not folder.is_dir():
            raise InputError(folder, "OpenPose JSON folder not found")
        files = sorted(folder.glob("*.json"))
        if not files:
            raise InputError(folder, "OpenPose JSON folder holds no .json files")
        frames = [read_openpose_frame(f) for f in files]
        kp = np.zeros((len(frames), N_JOINTS, 2), np.float32)
        cf = np.zeros((len(frames), N_JOINTS), np.float32)
        for t, people in enumerate(frames):
            if people:
                best = max(people, key=lambda p: float(p[1].sum()))
                kp[t], cf[t] = best
        if size is None:
            present = kp[cf > 0]
            if len(present) == 0:
                raise InputError(folder, "no person found in any OpenPose frame")
            size = (int(np.ceil(present[:, 0].max())) + 1, int(np.ceil(present[:, 1].max())) + 1)
        return cls(kp, cf, fps, size, meta={"source": str(folder)}).validate(folder)

    def to_openpose_json(self, folder: str | os.PathLike) -> None:
        """Write one BODY_25 ``%012d_keypoints.json`` per frame (joints we lack are 0)."""
        body = skeleton.to_body25(self.keypoints, self.confidence)
        with atomic_path(folder, suffix="") as tmp:
            tmp.mkdir()
            for t in range(len(self)):
                person = {"person_id": [-1], "pose_keypoints_2d": body[t].reshape(-1).round(3).tolist()}
                (tmp / f"{t:012d}_keypoints.json").write_text(json.dumps({"version": 1.3, "people": [person]}))

    # --- transforms -----------------------------------------------------------------
    def replace(self, keypoints=None, confidence=None, fps=None, **kw) -> "PoseSequence":
        return PoseSequence(
            self.keypoints if keypoints is None else keypoints,
            self.confidence if confidence is None else confidence,
            self.fps if fps is None else fps,
            kw.get("size", self.size),
            kw.get("style", self.style),
            dict(kw.get("meta", self.meta)),
        )

    def resample(self, fps: float, n_frames: int | None = None) -> "PoseSequence":
        """Linear interpolation in time onto frames at ``fps`` (frame t at t/fps seconds).

        A joint is present at a new frame only if present at both neighbouring source frames.
        """
        if fps <= 0:
            raise ValueError(f"fps must be positive, got {fps}")
        n = int(round(len(self) * fps / self.fps)) if n_frames is None else int(n_frames)
        if not 0 <= n <= MAX_FRAMES:  # checked before the index arrays are made
            raise InputError(
                self.meta.get("source"), f"resampling to {fps:g} fps would give {n} frames (at most {MAX_FRAMES})"
            )
        src = np.arange(n) * self.fps / fps
        i0 = np.clip(np.floor(src).astype(int), 0, len(self) - 1)
        i1 = np.clip(i0 + 1, 0, len(self) - 1)
        w = (src - i0).clip(0, 1)[:, None, None].astype(np.float32)
        kp = self.keypoints[i0] * (1 - w) + self.keypoints[i1] * w
        c0, c1 = self.confidence[i0], self.confidence[i1]
        cf = np.where((c0 > 0) & (c1 > 0), c0 * (1 - w[..., 0]) + c1 * w[..., 0], 0).astype(np.float32)
        kp = np.where((cf > 0)[..., None], kp, 0).astype(np.float32)
        return self.replace(kp, cf, fps)

    def fill_gaps(self, max_gap: int = 10) -> "PoseSequence":
        """Linearly interpolate each joint over missing runs of at most ``max_gap`` frames
        that have a present frame on both sides; filled joints get half the lower confidence."""
        kp, cf = self.keypoints.copy(), self.confidence.copy()
        for j in range(N_JOINTS):
            present = np.flatnonzero(cf[:, j] > 0)
            for a, b in zip(present[:-1], present[1:]):
                gap = b - a - 1
                if 0 < gap <= max_gap:
                    w = (np.arange(1, gap + 1) / (gap + 1))[:, None]
                    kp[a + 1 : b, j] = kp[a, j] * (1 - w) + kp[b, j] * w
                    cf[a + 1 : b, j] = 0.5 * min(cf[a, j], cf[b, j])
        return self.replace(kp, cf)

    def smooth(self, sigma_frames: float = 1.0) -> "PoseSequence":
        """Gaussian smoothing in time that ignores missing joints (normalized convolution)."""
        from scipy.ndimage import gaussian_filter1d

        if sigma_frames <= 0:
            return self.replace()
        w = (self.confidence > 0).astype(np.float64)
        num = gaussian_filter1d(self.keypoints * w[..., None], sigma_frames, axis=0, mode="nearest")
        den = gaussian_filter1d(w, sigma_frames, axis=0, mode="nearest")[..., None]
        kp = np.where(w[..., None] > 0, num / np.maximum(den, 1e-6), 0).astype(np.float32)
        return self.replace(kp, self.confidence.copy())

    def mirrored(self) -> "PoseSequence":
        kp, cf = skeleton.mirror(self.keypoints, self.confidence, self.size[0])
        return self.replace(kp, cf)

    def slice(self, start: int, stop: int) -> "PoseSequence":
        return self.replace(self.keypoints[start:stop].copy(), self.confidence[start:stop].copy())

    def normalized(self) -> tuple[np.ndarray, np.ndarray, float]:
        """Body-centred, height-scaled keypoints (see ``skeleton.normalize``)."""
        return skeleton.normalize(self.keypoints, self.confidence)


def read_openpose_frame(path: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    """All people of one OpenPose JSON file as our 21 joints [(kp (21,2), cf (21,)), ...]."""
    try:
        if Path(path).stat().st_size > MAX_JSON_BYTES:
            raise InputError(path, f"OpenPose JSON file is larger than {MAX_JSON_BYTES >> 20} MB")
        data = json.loads(Path(path).read_text())
        people = data["people"]
        if not isinstance(people, list):
            raise TypeError("'people' is not a list")
        out = []
        for p in people:
            body = np.asarray(p["pose_keypoints_2d"], np.float32).reshape(25, 3)
            rh = p.get("hand_right_keypoints_2d") or None
            lh = p.get("hand_left_keypoints_2d") or None
            rh = None if rh is None else np.asarray(rh, np.float32).reshape(21, 3)
            lh = None if lh is None else np.asarray(lh, np.float32).reshape(21, 3)
            out.append(skeleton.from_body25(body, rh, lh))
        return out
    except (
        OSError,
        UnicodeDecodeError,
        json.JSONDecodeError,
        KeyError,
        TypeError,
        ValueError,
        OverflowError,
        RecursionError,
        AttributeError,
    ) as err:
        raise InputError(path, f"not a readable OpenPose BODY_25 JSON file ({type(err).__name__}: {err})") from None
