"""Pose estimators behind one small interface, returning the contract's 21 joints.

``backend.detect(frame_rgb, index)`` -> every person it finds in the whole frame;
``backend.detect_in(frame_rgb, index, box, avoid=None)`` -> people inside a region (a
crop, so a small person is seen at a useful size), with the ``Avoid`` people painted out
so that a single-person detector cannot pick up someone else there. Each person is a
``Person`` that unpacks as ``kp (21, 2), cf (21,)`` in frame pixels.

Backends: ``MediaPipeBackend`` (legacy ``mediapipe.solutions.pose``, model complexity 1,
whose model ships inside the wheel) and ``OpenPoseJsonBackend`` (a folder of OpenPose
BODY_25 ``*_keypoints.json`` files, hand keypoints used when present).
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from generator.contract.errors import InputError, quiet_native_stderr
from generator.contract.poses import read_openpose_frame
from generator.contract.skeleton import from_mediapipe33

MEDIAPIPE_INSTALL = (
    'pip install --no-deps mediapipe==0.10.14 && pip install absl-py attrs flatbuffers matplotlib "protobuf>=4.25.3,<5"'
)
MASK_SIZE = 96  # person masks are kept this small between the two passes of prepare


@dataclass
class Person:
    keypoints: np.ndarray  # (21, 2) frame pixels
    confidence: np.ndarray  # (21,) in [0, 1]
    mask: np.ndarray | None = None  # (h, w) float32 in [0, 1] covering mask_box
    mask_box: tuple[float, float, float, float] | None = None  # x0, y0, x1, y1 in frame pixels

    def __iter__(self):
        yield self.keypoints
        yield self.confidence


def pose_box(kp: np.ndarray, cf: np.ndarray, min_conf: float = 0.2) -> tuple[float, float, float, float] | None:
    """Bounding box (x0, y0, x1, y1) of the confident joints, or None with fewer than 3."""
    ok = cf >= min_conf
    if ok.sum() < 3:
        return None
    p = kp[ok]
    return float(p[:, 0].min()), float(p[:, 1].min()), float(p[:, 0].max()), float(p[:, 1].max())


def square_around(box, scale: float) -> tuple[float, float, float, float]:
    """A square centred on ``box`` whose side is ``scale`` times the box's longer side."""
    x0, y0, x1, y1 = box
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    half = max(x1 - x0, y1 - y0, 8.0) * scale / 2
    return cx - half, cy - half, cx + half, cy + half


def crop_square(
    frame: np.ndarray, box, out_size: int, border=cv2.BORDER_REPLICATE, interpolation=cv2.INTER_AREA
) -> tuple[np.ndarray, float]:
    """Crop square ``box`` (may reach outside the frame) resized to out_size; returns
    (crop, scale) with crop position = (frame position - box origin) * scale."""
    x0, y0, x1, y1 = box
    scale = out_size / max(x1 - x0, 1e-6)
    h, w = frame.shape[:2]
    # only the part of the frame under the box (plus a pixel for interpolation) is resampled;
    # it starts at the box's own pixel so that a pre-shrink's blocks line up with the crop's
    ix0, iy0 = max(int(np.floor(x0)), 0), max(int(np.floor(y0)), 0)
    ix1, iy1 = min(int(np.ceil(x1)) + 2, w), min(int(np.ceil(y1)) + 2, h)
    if ix1 - ix0 < 1 or iy1 - iy0 < 1:  # entirely outside: sample the nearest edge
        ix0, iy0, ix1, iy1 = min(max(ix0, 0), w - 1), min(max(iy0, 0), h - 1), 0, 0
        ix1, iy1 = ix0 + 1, iy0 + 1
    part = frame[iy0:iy1, ix0:ix1]
    sx = sy = 1.0
    shrink = int(1 / scale)
    if shrink >= 2 and interpolation == cv2.INTER_AREA:
        # warpAffine has no area filter: pre-shrink so that sampling does not alias
        nx, ny = max(1, part.shape[1] // shrink), max(1, part.shape[0] // shrink)
        part = part[: ny * shrink, : nx * shrink]  # whole blocks, so each small pixel is one block
        small = cv2.resize(part, (nx, ny), interpolation=cv2.INTER_AREA)
        sx, sy = small.shape[1] / part.shape[1], small.shape[0] / part.shape[0]
        part = small
    # continuous coordinates (pixel j covers [j, j + 1)) map as (x - x0) * scale; in pixel
    # indices, and through the pre-shrink, that is:
    m = np.float32(
        [[scale / sx, 0, (0.5 / sx + ix0 - x0) * scale - 0.5], [0, scale / sy, (0.5 / sy + iy0 - y0) * scale - 0.5]]
    )
    out = cv2.warpAffine(part, m, (out_size, out_size), flags=cv2.INTER_LINEAR, borderMode=border)
    return out, scale


def paint_out(frame: np.ndarray, avoid: np.ndarray | None) -> np.ndarray:
    """Fill the pixels of a (H, W) bool mask with the frame's mean colour."""
    if avoid is None or not avoid.any():
        return frame
    out = frame.copy()
    out[avoid] = frame.reshape(-1, 3).mean(0).astype(np.uint8)
    return out


class PoseBackend:
    """Base: ``detect`` and ``detect_in``; a context manager that frees its models."""

    name = "base"
    single_person = False  # True: one person per call, so a crop may need painting out

    def detect(self, frame_rgb: np.ndarray, index: int | None = None) -> list[Person]:
        raise InputError(None, f"pose backend {self.name!r} cannot detect")

    def detect_in(
        self, frame_rgb: np.ndarray, index: int | None, box, avoid: Avoid | None = None, track: bool = True
    ) -> list[Person]:
        """People whose pose box overlaps ``box`` (default: filter whole-frame detections)."""
        out = []
        for p in self.detect(frame_rgb, index):
            b = pose_box(p.keypoints, p.confidence)
            if b is not None and b[0] < box[2] and b[2] > box[0] and b[1] < box[3] and b[3] > box[1]:
                out.append(p)
        return out

    def second_chance(self, frame_rgb: np.ndarray, index: int | None, box, avoid: Avoid | None = None):
        """Harder looks at a region where the dancer was not found, one candidate list at a
        time (the caller stops at the first it accepts). Default: nothing more to try."""
        return iter(())

    def reset_tracking(self) -> None:
        """Forget any frame-to-frame state (called when the caller's track is lost)."""

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def mediapipe_available() -> bool:
    return importlib.util.find_spec("mediapipe") is not None


@contextlib.contextmanager
def _quiet_native_stderr():
    """MediaPipe's C++ (TFLite, absl before InitializeLog) writes INFO/W0000 lines straight to fd 2,
    which GLOG_minloglevel does not stop: they would break the CLI's one-line errors. Silenced
    around its calls; D2V_MEDIAPIPE_LOGS=1 keeps them."""
    if os.environ.get("D2V_MEDIAPIPE_LOGS") == "1":
        yield
        return
    with quiet_native_stderr():
        yield


def _import_mediapipe_pose():
    if not mediapipe_available():
        raise InputError(
            None,
            f"MediaPipe is not installed (needed to find poses in a video; or pass "
            f"--openpose-json DIR). Install it with: {MEDIAPIPE_INSTALL}",
        )
    os.environ.setdefault("GLOG_minloglevel", "2")
    # protobuf 4 warns on every call of MediaPipe's legacy solution API; nothing to act on
    warnings.filterwarnings("ignore", message=r"SymbolDatabase\.GetPrototype\(\) is deprecated")
    try:
        from mediapipe.python.solutions import pose as mp_pose
    except Exception as err:  # a broken install: name it, with the fix
        raise InputError(
            None,
            f"MediaPipe is installed but does not import ({type(err).__name__}: {err}); "
            f"reinstall it with: {MEDIAPIPE_INSTALL}",
        ) from None
    return mp_pose


class MediaPipeBackend(PoseBackend):
    """MediaPipe Pose (33 landmarks -> 21 joints), one person per call.

    ``detect`` runs the still-image mode on the whole frame and finds up to
    ``max_people`` by painting out each person found (their segmentation mask) and
    looking again; when it finds no one in a big frame it searches overlapping tiles
    (people under ~100 pixels). ``detect_in`` crops a square region to ``crop_size`` pixels and, with
    ``track=True``, runs the video mode, which follows the person it locked on to.
    """

    name = "mediapipe"
    single_person = True

    def __init__(
        self,
        max_people: int = 2,
        crop_size: int = 384,
        segmentation: bool = True,
        min_detection_confidence: float = 0.5,
    ):
        self._mp_pose = _import_mediapipe_pose()
        self.max_people, self.crop_size, self.segmentation = max_people, crop_size, segmentation
        self._min_det = min_detection_confidence
        self._still = self._make(static=True)
        self._video = None

    def _make(self, static: bool):
        return self._mp_pose.Pose(
            static_image_mode=static,
            model_complexity=1,
            enable_segmentation=self.segmentation,
            smooth_segmentation=not static,
            min_detection_confidence=self._min_det,
            min_tracking_confidence=0.5,
        )

    def _run(self, model, image: np.ndarray, origin=(0.0, 0.0), scale: float = 1.0) -> Person | None:
        with _quiet_native_stderr():
            result = model.process(np.ascontiguousarray(image))
        if result.pose_landmarks is None:
            return None
        h, w = image.shape[:2]
        pts = np.array([[lm.x * w, lm.y * h, lm.visibility] for lm in result.pose_landmarks.landmark], np.float32)
        pts[:, :2] = pts[:, :2] / scale + np.asarray(origin, np.float32)
        kp, cf = from_mediapipe33(pts)
        mask = box = None
        if result.segmentation_mask is not None:
            mask = cv2.resize(
                np.asarray(result.segmentation_mask, np.float32), (MASK_SIZE, MASK_SIZE), interpolation=cv2.INTER_AREA
            )
            box = (origin[0], origin[1], origin[0] + w / scale, origin[1] + h / scale)
        return Person(kp, cf, mask, box)

    def detect(self, frame_rgb: np.ndarray, index: int | None = None) -> list[Person]:
        people = self._detect_whole(frame_rgb)
        if not people and max(frame_rgb.shape[:2]) >= 2 * self.crop_size:
            people = self._detect_tiles(frame_rgb)
        return people

    def _detect_tiles(self, frame_rgb: np.ndarray) -> list[Person]:
        """Overlapping square tiles half the frame's short side: finds people too small for
        the whole frame (the detector sees a 224-pixel image)."""
        h, w = frame_rgb.shape[:2]
        side = min(h, w) // 2
        stride = side // 2
        xs = sorted({*range(0, w - side + 1, stride), w - side})
        ys = sorted({*range(0, h - side + 1, stride), h - side})
        people: list[Person] = []
        for y in ys:
            for x in xs:
                crop, scale = crop_square(frame_rgb, (x, y, x + side, y + side), self.crop_size)
                p = self._run(self._still, crop, origin=(x, y), scale=scale)
                if p is None:
                    continue
                hip = p.keypoints[8]
                if any((b := pose_box(*q)) and b[0] <= hip[0] <= b[2] and b[1] <= hip[1] <= b[3] for q in people):
                    continue  # the same person seen from an overlapping tile
                people.append(p)
                if len(people) >= self.max_people:
                    return people
        return people

    def _detect_whole(self, frame_rgb: np.ndarray) -> list[Person]:
        people, image = [], frame_rgb
        for _ in range(self.max_people):
            p = self._run(self._still, image)
            if p is None:
                break
            people.append(p)
            image = paint_out(image, _coarse_mask(p, frame_rgb.shape[:2], dilate=0.05))
        return people

    def detect_in(self, frame_rgb, index, box, avoid=None, track=True) -> list[Person]:
        crop, scale = crop_square(frame_rgb, box, self.crop_size)
        if avoid is not None:
            crop = paint_out(crop, avoid.mask(crop.shape[:2], box[:2], scale))
        if track and self._video is None:
            self._video = self._make(static=False)
        p = self._run(self._video if track else self._still, crop, origin=box[:2], scale=scale)
        return [] if p is None else [p]

    # (crop scale relative to the search box, mirrored): the still-image model re-detects
    # where the video model's tracking lost the body; a mirrored crop reads many poses the
    # detector misses (it is not mirror-symmetric: a back view mid-spin, crossed limbs); a
    # wider crop holds a limb flung out of the box, a tighter one a blurred or far dancer.
    SECOND_CHANCE = ((1.0, False), (1.0, True), (1.5, False), (0.75, False), (1.5, True), (0.75, True))

    def second_chance(self, frame_rgb, index, box, avoid=None):
        for grow, flip in self.SECOND_CHANCE:
            b = square_around(box, grow)
            crop, scale = crop_square(frame_rgb, b, self.crop_size)
            if avoid is not None:
                crop = paint_out(crop, avoid.mask(crop.shape[:2], b[:2], scale))
            p = self._run(self._still, crop[:, ::-1] if flip else crop)
            if p is None:
                continue
            kp, cf = p.keypoints, p.confidence
            if flip:  # back to the crop's own side: x -> width - x, and the person's left is right
                kp, cf = mirror_joints(kp, cf, crop.shape[1])
            kp = np.where((cf > 0)[:, None], kp / scale + np.asarray(b[:2], np.float32), 0).astype(np.float32)
            mask = None if p.mask is None else (p.mask[:, ::-1].copy() if flip else p.mask)
            yield [Person(kp, cf, mask, None if mask is None else (b[0], b[1], b[2], b[3]))]

    def reset_tracking(self) -> None:
        if self._video is not None:
            self._video.close()
            self._video = None

    def close(self) -> None:
        self.reset_tracking()
        if self._still is not None:
            self._still.close()
            self._still = None


def mirror_joints(kp: np.ndarray, cf: np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray]:
    """Joints found in a mirrored image, in the unmirrored one (continuous x -> width - x;
    left and right swapped, since the detector names the mirrored person's sides)."""
    from generator.contract.skeleton import MIRROR

    out = kp[list(MIRROR)].copy()
    out[:, 0] = width - out[:, 0]
    return out, cf[list(MIRROR)].copy()


def person_mask(
    person: Person,
    shape: tuple[int, int],
    dilate: float = 0.0,
    limb_width: float = 0.12,
    origin=(0.0, 0.0),
    scale: float = 1.0,
) -> np.ndarray:
    """(H, W) bool pixels of a person in an image whose pixel = (frame pixel - origin) *
    scale: the segmentation mask when the backend gave one, else the skeleton drawn with a
    filled torso, a head disk and limbs ``limb_width`` of the height thick. ``dilate``
    grows it by that fraction of the person's height."""
    h, w = shape
    ox, oy = origin
    kp = (person.keypoints - (ox, oy)) * scale
    box = pose_box(kp, person.confidence, 0.05)
    height = 1.0 if box is None else max(box[3] - box[1], box[2] - box[0], 1.0)
    out = np.zeros((h, w), np.uint8)
    if person.mask is not None and person.mask_box is not None:
        x0, y0, x1, y1 = person.mask_box
        s = scale * (x1 - x0) / MASK_SIZE
        m = np.float32([[s, 0, (x0 - ox) * scale], [0, s, (y0 - oy) * scale]])
        out = (cv2.warpAffine(person.mask, m, (w, h), flags=cv2.INTER_LINEAR) > 0.5).astype(np.uint8)
    else:
        from generator.contract.skeleton import LIMBS, J

        ok = person.confidence > 0.05
        thick = max(2, int(height * limb_width))
        for a, b in LIMBS:
            if ok[a] and ok[b]:
                cv2.line(out, tuple(int(v) for v in kp[a]), tuple(int(v) for v in kp[b]), 1, thick)
        torso = [J["r_shoulder"], J["l_shoulder"], J["l_hip"], J["r_hip"]]
        if ok[torso].all():
            cv2.fillConvexPoly(out, np.round(kp[torso]).astype(np.int32), 1)
        if ok[J["nose"]]:  # the head (and hair) reaches above the nose
            head = kp[J["nose"]] - (0, 0.04 * height)
            cv2.circle(out, tuple(int(v) for v in head), int(height * 0.1), 1, -1)
    if dilate > 0:
        r = max(1, int(height * dilate))
        out = cv2.dilate(out, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
    return out.astype(bool)


def _coarse_mask(person: Person, shape: tuple[int, int], dilate: float, factor: int = 4) -> np.ndarray:
    """person_mask computed at 1/factor resolution (a big frame's dilation is slow)."""
    h, w = shape
    small = person_mask(person, (-(-h // factor), -(-w // factor)), dilate, scale=1 / factor)
    return cv2.resize(small.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)


@dataclass
class Avoid:
    """People to paint out of a crop (grown by ``dilate`` of their height), sparing the
    pixels of ``keep`` (the dancer's last skeleton, drawn thin)."""

    people: list[Person]
    keep: Person | None = None
    dilate: float = 0.02

    def mask(self, shape, origin=(0.0, 0.0), scale: float = 1.0) -> np.ndarray:
        out = np.zeros(shape, bool)
        for p in self.people:
            out |= person_mask(p, shape, self.dilate, origin=origin, scale=scale)
        if self.keep is not None:
            out &= ~person_mask(self.keep, shape, limb_width=0.06, origin=origin, scale=scale)
        return out


class OpenPoseJsonBackend(PoseBackend):
    """OpenPose output: frame ``index`` is the index-th ``*.json`` in name order."""

    name = "openpose-json"

    def __init__(self, folder: str | os.PathLike):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise InputError(self.folder, "OpenPose JSON folder not found")
        self.files = sorted(self.folder.glob("*.json"))
        if not self.files:
            raise InputError(self.folder, "OpenPose JSON folder holds no .json files")

    def __len__(self) -> int:
        return len(self.files)

    def detect(self, frame_rgb: np.ndarray | None, index: int | None = None) -> list[Person]:
        if index is None:
            raise InputError(self.folder, "OpenPose JSON frames need a frame index")
        if index >= len(self.files):
            return []
        return [Person(kp, cf) for kp, cf in read_openpose_frame(self.files[index])]


def make_backend(openpose_json: str | os.PathLike | None = None, **kw) -> PoseBackend:
    """The OpenPose JSON folder when given, else MediaPipe (InputError naming the install)."""
    if openpose_json is not None:
        return OpenPoseJsonBackend(openpose_json)
    return MediaPipeBackend(**kw)
