"""Exemplar warping: a real frame of the dancer, bent part by part into the pose to draw.

A renderer trained on a few hundred frames of one person has to invent that person's face,
hands and clothes for every pose it has not seen, and a small network invents a blur. What it
has seen is better: for each pose to draw, the frame of a stored bank whose pose is nearest
is cut into body parts (head, torso, upper and lower arms and legs: each pixel of the
dancer's mask goes to the part whose bones are closest) and each part is moved by the affine
map that takes its bones onto the target's (``cv2.warpAffine``). The warped picture and its
coverage are four more input channels, and a composite renderer draws over the warped
picture laid on the room; the network learns to fix seams, shading and what no part covers
(Balakrishnan et al. 2018, "Synthesizing Images of Humans in Unseen Poses", do the same with
learned masks and a U-Net).

The bank is chosen from the training frames by farthest-point sampling over poses and is
stored in the renderer's weights file, so rendering needs nothing else.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import cv2
import numpy as np

from generator.contract.skeleton import J, N_JOINTS

EXEMPLAR_CHANNELS = 4  # warped RGB (premultiplied by coverage) and the coverage, in [-1, 1]
STATE_PREFIX = "exemplar."  # the bank's tensors in a renderer weights file
BANK_FIELDS = ("images", "parts", "keypoints", "confidence", "frames")


@dataclass(frozen=True)
class Part:
    name: str
    frame: tuple[int, ...]  # joints whose positions fix the part's affine map
    bones: tuple[tuple[int, int], ...]  # segments whose nearness assigns pixels to the part


def _bones(*pairs: tuple[str, str]) -> tuple[tuple[int, int], ...]:
    return tuple((J[a], J[b]) for a, b in pairs)


# Drawn in this order (later parts cover earlier ones): legs behind the torso, arms in front.
PARTS = (
    Part("r_thigh", (J["r_hip"], J["r_knee"]), _bones(("r_hip", "r_knee"))),
    Part("l_thigh", (J["l_hip"], J["l_knee"]), _bones(("l_hip", "l_knee"))),
    Part("r_shin", (J["r_knee"], J["r_ankle"]), _bones(("r_knee", "r_ankle"), ("r_ankle", "r_big_toe"))),
    Part("l_shin", (J["l_knee"], J["l_ankle"]), _bones(("l_knee", "l_ankle"), ("l_ankle", "l_big_toe"))),
    Part(
        "torso",
        (J["neck"], J["r_shoulder"], J["l_shoulder"], J["mid_hip"], J["r_hip"], J["l_hip"]),
        _bones(
            ("neck", "mid_hip"),
            ("r_shoulder", "r_hip"),
            ("l_shoulder", "l_hip"),
            ("r_shoulder", "l_shoulder"),
            ("r_hip", "l_hip"),
        ),
    ),
    Part(
        "head",
        (J["neck"], J["nose"], J["r_ear"], J["l_ear"]),
        _bones(("nose", "r_ear"), ("nose", "l_ear"), ("r_ear", "l_ear")),
    ),
    Part("r_upper_arm", (J["r_shoulder"], J["r_elbow"]), _bones(("r_shoulder", "r_elbow"))),
    Part("l_upper_arm", (J["l_shoulder"], J["l_elbow"]), _bones(("l_shoulder", "l_elbow"))),
    Part("r_forearm", (J["r_elbow"], J["r_wrist"]), _bones(("r_elbow", "r_wrist"), ("r_wrist", "r_hand"))),
    Part("l_forearm", (J["l_elbow"], J["l_wrist"]), _bones(("l_elbow", "l_wrist"), ("l_wrist", "l_hand"))),
)
_CORE = np.array(
    [
        J[n]
        for n in (
            "neck",
            "r_shoulder",
            "l_shoulder",
            "mid_hip",
            "r_hip",
            "l_hip",
            "r_elbow",
            "l_elbow",
            "r_wrist",
            "l_wrist",
            "r_knee",
            "l_knee",
            "r_ankle",
            "l_ankle",
            "nose",
        )
    ]
)
MIN_BONE = 1.0  # pixels: a shorter bone gives no direction to map
LAYER_CACHE = 8  # bank frames whose cut-out parts are kept ready
PART_REACH = 0.75  # spines: mask pixels farther from every bone belong to no part
MIN_TORSO_DET = 0.05  # a torso map squashing its area below this (or mirroring it) is not trusted


def _segment_distance(xy: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip(((xy - a) @ ab) / max(float(ab @ ab), 1e-6), 0.0, 1.0)
    return np.linalg.norm(xy - (a + t[:, None] * ab), axis=1)


def part_map(mask: np.ndarray, keypoints: np.ndarray, confidence: np.ndarray) -> np.ndarray:
    """(S, S) uint8: 1 + the index in PARTS of the part each mask pixel belongs to (the part
    with the nearest bone), 0 outside the mask, where no part's joints were seen, and farther
    than ``PART_REACH`` spines from every bone (a stray blob of the mask would be flung about
    by whichever limb it fell to)."""
    h, w = mask.shape
    ys, xs = np.nonzero(mask)
    out = np.zeros((h, w), np.uint8)
    if len(xs) == 0:
        return out
    spine = _body_size(keypoints, confidence) or 0.25 * max(h, w)
    xy = np.stack([xs, ys], 1).astype(np.float32)
    best = np.full(len(xs), np.inf, np.float32)
    label = np.zeros(len(xs), np.uint8)
    for k, part in enumerate(PARTS):
        for a, b in part.bones:
            if confidence[a] > 0 and confidence[b] > 0:
                d = _segment_distance(xy, keypoints[a], keypoints[b])
                closer = d < best
                best[closer], label[closer] = d[closer], k + 1
    out[ys, xs] = np.where(best <= PART_REACH * spine, label, 0)
    return out


def _bone_affine(src: np.ndarray, dst: np.ndarray, width_scale: float) -> np.ndarray | None:
    """The 2x3 map taking bone src[0]->src[1] onto dst[0]->dst[1], stretching along the bone
    and scaling across it by the bodies' size ratio (a limb keeps its thickness)."""
    u, v = src[1] - src[0], dst[1] - dst[0]
    lu, lv = float(np.linalg.norm(u)), float(np.linalg.norm(v))
    if lu < MIN_BONE or lv < MIN_BONE:
        return None
    nu, nv = np.array([-u[1], u[0]]) / lu, np.array([-v[1], v[0]]) / lv
    a = np.float32([src[0], src[1], src[0] + 10 * nu])
    b = np.float32([dst[0], dst[1], dst[0] + 10 * width_scale * nv])
    return cv2.getAffineTransform(a, b)


def _least_squares_affine(src: np.ndarray, dst: np.ndarray) -> np.ndarray | None:
    if len(src) < 3:
        return None
    design = np.concatenate([src, np.ones((len(src), 1))], 1)
    sol, _, rank, _ = np.linalg.lstsq(design, dst, rcond=None)
    return None if rank < 3 else sol.T.astype(np.float64)


def _similarity(src: np.ndarray, dst: np.ndarray) -> np.ndarray | None:
    """Least-squares rotation + uniform scale + shift (a head keeps its shape)."""
    if len(src) < 2:
        return None
    m, _ = cv2.estimateAffinePartial2D(src.astype(np.float32), dst.astype(np.float32), method=cv2.LMEDS)
    return m


def _body_size(kp: np.ndarray, cf: np.ndarray) -> float | None:
    a, b = J["neck"], J["mid_hip"]
    if cf[a] > 0 and cf[b] > 0:
        return float(np.linalg.norm(kp[a] - kp[b]))
    return None


def part_affines(src_kp, src_cf, dst_kp, dst_cf) -> list[np.ndarray | None]:
    """One 2x3 source-to-target map per part of PARTS (None where the joints are missing)."""
    s_src, s_dst = _body_size(src_kp, src_cf), _body_size(dst_kp, dst_cf)
    width_scale = s_dst / s_src if s_src and s_dst and s_src > MIN_BONE else 1.0
    out = []
    for part in PARTS:
        seen = [j for j in part.frame if src_cf[j] > 0 and dst_cf[j] > 0]
        if len(part.frame) == 2:
            m = (
                _bone_affine(src_kp[list(part.frame)], dst_kp[list(part.frame)], width_scale)
                if len(seen) == 2
                else None
            )
        elif part.name == "head":
            m = _similarity(src_kp[seen], dst_kp[seen])
        else:
            m = _least_squares_affine(src_kp[seen], dst_kp[seen])
            # a side view puts the torso joints nearly on a line: shear, blow-up or a mirror
            # follow; the spine's own map is then the safer guess
            det = None if m is None else float(np.linalg.det(m[:, :2]))
            if det is None or not (MIN_TORSO_DET * width_scale**2 <= det <= width_scale**2 / MIN_TORSO_DET):
                spine = [J["neck"], J["mid_hip"]]
                ok = all(src_cf[j] > 0 and dst_cf[j] > 0 for j in spine)
                m = _bone_affine(src_kp[spine], dst_kp[spine], width_scale) if ok else None
        out.append(m)
    return out


def pose_descriptor(keypoints: np.ndarray, confidence: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Core joints relative to the mid hip in units of the spine, and their seen flags:
    what the nearest exemplar is chosen by (where the body is and how big is the warp's job)."""
    kp, cf = np.asarray(keypoints, np.float32), np.asarray(confidence, np.float32)
    centre = kp[..., J["mid_hip"], :]
    spine = np.linalg.norm(kp[..., J["neck"], :] - centre, axis=-1)
    spine = np.where(spine > MIN_BONE, spine, np.maximum(np.median(spine), MIN_BONE))
    desc = (kp[..., _CORE, :] - centre[..., None, :]) / spine[..., None, None]
    return desc, cf[..., _CORE] > 0


class ExemplarBank:
    """Frames of the dancer with their poses and part maps, at the renderer's size.

    images (K, S, S, 3) uint8 RGB; parts (K, S, S) uint8 from ``part_map``; keypoints (K, 21, 2)
    and confidence (K, 21) in the bank's pixels; frames (K,) the source frame index of each
    (training excludes a frame's neighbours, so the network learns to mend an imperfect warp).
    """

    def __init__(
        self, images: np.ndarray, parts: np.ndarray, keypoints: np.ndarray, confidence: np.ndarray, frames: np.ndarray
    ):
        self.images, self.parts = np.ascontiguousarray(images, np.uint8), np.ascontiguousarray(parts, np.uint8)
        self.keypoints, self.confidence = np.asarray(keypoints, np.float32), np.asarray(confidence, np.float32)
        self.frames = np.asarray(frames, np.int64)
        k = len(self.images)
        if not (self.parts.shape[0] == len(self.keypoints) == len(self.confidence) == len(self.frames) == k) or k == 0:
            raise ValueError(f"exemplar bank: inconsistent or empty arrays ({k} images)")
        self.size = self.images.shape[1]
        self._desc, self._seen = pose_descriptor(self.keypoints, self.confidence)
        self._layers: dict[int, list] = {}
        self._lock = threading.Lock()  # several render streams share one bank

    @classmethod
    def choose(cls, images, masks, keypoints, confidence, count: int, candidates=None) -> "ExemplarBank":
        """Up to ``count`` frames spread over the poses (farthest-point sampling from the first
        candidate), each cut into parts by its person mask (``masks``: an (N, S, S) array or a
        function of the frame index)."""
        idx = np.arange(len(images)) if candidates is None else np.asarray(candidates)
        # frames without a neck and mid hip have no body frame to compare or map: never exemplars
        spine = (confidence[idx][:, J["neck"]] > 0) & (confidence[idx][:, J["mid_hip"]] > 0)
        idx = idx[spine] if spine.any() else idx
        desc, seen = pose_descriptor(keypoints[idx], confidence[idx])
        pick = [0]
        dist = _pose_distance(desc, seen, desc[0], seen[0])
        for _ in range(min(count, len(idx)) - 1):
            k = int(np.argmax(dist))
            pick.append(k)
            dist = np.minimum(dist, _pose_distance(desc, seen, desc[k], seen[k]))
        chosen = idx[np.unique(pick)]
        mask_of = masks if callable(masks) else masks.__getitem__
        parts = np.stack([part_map(mask_of(int(t)), keypoints[t], confidence[t]) for t in chosen])
        return cls(images[chosen], parts, keypoints[chosen], confidence[chosen], chosen)

    def state(self) -> dict[str, np.ndarray]:
        """The bank as named arrays (``STATE_PREFIX`` + field), to store beside the network."""
        return {STATE_PREFIX + name: getattr(self, name) for name in BANK_FIELDS}

    @classmethod
    def from_state(cls, tensors: dict, size: int) -> "ExemplarBank":
        """The bank stored in a weights file's tensors (numpy arrays or torch tensors);
        ValueError when a field is missing or the shapes do not agree with ``size``."""
        missing = [n for n in BANK_FIELDS if STATE_PREFIX + n not in tensors]
        if missing:
            raise ValueError(f"exemplar bank incomplete: no {', '.join(missing)}")
        arr = {
            n: np.asarray(
                tensors[STATE_PREFIX + n].numpy()
                if hasattr(tensors[STATE_PREFIX + n], "numpy")
                else tensors[STATE_PREFIX + n]
            )
            for n in BANK_FIELDS
        }
        kinds = {"images": "u", "parts": "u", "frames": "i", "keypoints": "f", "confidence": "f"}
        for name, kind in kinds.items():
            if arr[name].dtype.kind != kind or (kind == "u" and arr[name].dtype.itemsize != 1):
                raise ValueError(f"exemplar bank: {name} has dtype {arr[name].dtype}")
        if arr["images"].ndim != 4:
            raise ValueError(f"exemplar bank: images has shape {arr['images'].shape}, want (K, S, S, 3)")
        k = len(arr["images"])
        want = {
            "images": (k, size, size, 3),
            "parts": (k, size, size),
            "keypoints": (k, N_JOINTS, 2),
            "confidence": (k, N_JOINTS),
            "frames": (k,),
        }
        for name, shape in want.items():
            if arr[name].shape != shape:
                raise ValueError(f"exemplar bank: {name} has shape {arr[name].shape}, want {shape}")
        if k == 0 or arr["parts"].max(initial=0) > len(PARTS):
            raise ValueError("exemplar bank: empty, or part labels out of range")
        if not (np.isfinite(arr["keypoints"]).all() and np.isfinite(arr["confidence"]).all()):
            raise ValueError("exemplar bank: keypoints are not finite")
        return cls(arr["images"], arr["parts"], arr["keypoints"], arr["confidence"], arr["frames"])

    def nearest(
        self, keypoints: np.ndarray, confidence: np.ndarray, exclude: int | None = None, window: int = 0
    ) -> int:
        """Index of the bank frame nearest in pose; ``exclude``: a source frame whose
        neighbours within ``window`` frames may not be picked (unless nothing else is left)."""
        desc, seen = pose_descriptor(keypoints, confidence)
        d = _pose_distance(self._desc, self._seen, desc, seen)
        if exclude is not None:
            near = np.abs(self.frames - exclude) <= window
            if not near.all():
                d = np.where(near, np.inf, d)
        return int(np.argmin(d))

    def _part_layers(self, k: int) -> list[tuple[np.ndarray, int, int] | None]:
        """Bank frame k's parts, each as (premultiplied RGB + coverage, float32 (h, w, 4), its
        box's left and top) cut to the part's box, or None for a part with no pixels. A few
        recent frames are kept (consecutive frames of a dance mostly share their exemplar)."""
        with self._lock:
            cached = self._layers.get(k)
        if cached is not None:
            return cached
        rgb = self.images[k].astype(np.float32) / 255.0
        # Each part overlaps its neighbours by a pixel (no seam shows through); only the
        # dancer's outline is softened.
        person = cv2.GaussianBlur((self.parts[k] > 0).astype(np.float32), (3, 3), 0)
        grow = np.ones((3, 3), np.uint8)
        layers = []
        for p in range(len(PARTS)):
            ys, xs = np.nonzero(self.parts[k] == p + 1)
            if len(xs) == 0:
                layers.append(None)
                continue
            x0, y0 = max(int(xs.min()) - 2, 0), max(int(ys.min()) - 2, 0)
            x1, y1 = min(int(xs.max()) + 3, self.size), min(int(ys.max()) + 3, self.size)
            m = cv2.dilate((self.parts[k, y0:y1, x0:x1] == p + 1).astype(np.uint8), grow)
            m = m.astype(np.float32) * person[y0:y1, x0:x1]
            layers.append((np.dstack([rgb[y0:y1, x0:x1] * m[..., None], m]), x0, y0))
        with self._lock:
            while len(self._layers) >= LAYER_CACHE:
                self._layers.pop(next(iter(self._layers)))
            self._layers[k] = layers
        return layers

    def warp(
        self, keypoints: np.ndarray, confidence: np.ndarray, exclude: int | None = None, window: int = 0
    ) -> np.ndarray:
        """(4, S, S) float32 in [-1, 1]: the nearest exemplar warped part by part onto the pose
        (RGB premultiplied by coverage, then the coverage). Each part is warped only over the
        box its own box maps to."""
        k = self.nearest(keypoints, confidence, exclude, window)
        maps = part_affines(self.keypoints[k], self.confidence[k], keypoints, confidence)
        out = np.zeros((self.size, self.size, 4), np.float32)
        for layer, m in zip(self._part_layers(k), maps):
            if m is None or layer is None:
                continue
            img, x0, y0 = layer
            h, w = img.shape[:2]
            corners = np.float64([[x0, y0, 1], [x0 + w, y0, 1], [x0, y0 + h, 1], [x0 + w, y0 + h, 1]]) @ m.T
            dx0, dy0 = np.floor(corners.min(0)).astype(int).clip(0, self.size)
            dx1, dy1 = np.ceil(corners.max(0)).astype(int).clip(0, self.size)
            if dx1 <= dx0 or dy1 <= dy0:
                continue
            # source crop -> full frame -> destination box: shift in, map, shift out
            shifted = m.astype(np.float64).copy()
            shifted[:, 2] += m[:, :2] @ np.float64([x0, y0]) - np.float64([dx0, dy0])
            warped = cv2.warpAffine(
                img, shifted, (int(dx1 - dx0), int(dy1 - dy0)), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
            )
            box = out[dy0:dy1, dx0:dx1]
            box *= 1.0 - warped[..., 3:4]
            box += warped
        return (out.transpose(2, 0, 1) * 2.0 - 1.0).astype(np.float32)


def split_bank(tensors: dict) -> tuple[dict, dict]:
    """A weights file's tensors as (the network's, the exemplar bank's)."""
    bank = {k: v for k, v in tensors.items() if k.startswith(STATE_PREFIX)}
    return {k: v for k, v in tensors.items() if not k.startswith(STATE_PREFIX)}, bank


def _pose_distance(desc: np.ndarray, seen: np.ndarray, one: np.ndarray, one_seen: np.ndarray) -> np.ndarray:
    both = seen & one_seen
    d = np.linalg.norm(desc - one, axis=-1)
    return (d * both).sum(-1) / np.maximum(both.sum(-1), 1) + 10.0 * (both.sum(-1) == 0)
