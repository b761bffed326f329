"""The 21-joint skeleton of the contract, its limbs and colours, and conversions from
other keypoint layouts (OpenPose BODY_25 + hands, COCO-17, MediaPipe-33, the 3D ballroom
mocap of Tang et al. 2018).

Every converter returns ``(keypoints (..., 21, 2) float32, confidence (..., 21) float32)``.
A joint the source lacks is derived where geometry allows, with its confidence scaled by
``DERIVED_CONFIDENCE``, or left missing (confidence 0, coordinates 0).
"""

from __future__ import annotations

import numpy as np

JOINTS = (
    "nose",
    "neck",
    "r_shoulder",
    "r_elbow",
    "r_wrist",
    "l_shoulder",
    "l_elbow",
    "l_wrist",
    "mid_hip",
    "r_hip",
    "r_knee",
    "r_ankle",
    "l_hip",
    "l_knee",
    "l_ankle",
    "r_ear",
    "l_ear",
    "r_hand",
    "l_hand",
    "r_big_toe",
    "l_big_toe",
)
N_JOINTS = len(JOINTS)
J = {name: i for i, name in enumerate(JOINTS)}

# (parent, child) pairs; each limb has one fixed colour (RGB) used by every drawing.
LIMBS = (
    (J["neck"], J["nose"]),
    (J["nose"], J["r_ear"]),
    (J["nose"], J["l_ear"]),
    (J["neck"], J["r_shoulder"]),
    (J["r_shoulder"], J["r_elbow"]),
    (J["r_elbow"], J["r_wrist"]),
    (J["r_wrist"], J["r_hand"]),
    (J["neck"], J["l_shoulder"]),
    (J["l_shoulder"], J["l_elbow"]),
    (J["l_elbow"], J["l_wrist"]),
    (J["l_wrist"], J["l_hand"]),
    (J["neck"], J["mid_hip"]),
    (J["mid_hip"], J["r_hip"]),
    (J["r_hip"], J["r_knee"]),
    (J["r_knee"], J["r_ankle"]),
    (J["r_ankle"], J["r_big_toe"]),
    (J["mid_hip"], J["l_hip"]),
    (J["l_hip"], J["l_knee"]),
    (J["l_knee"], J["l_ankle"]),
    (J["l_ankle"], J["l_big_toe"]),
)
N_LIMBS = len(LIMBS)


def _limb_colours() -> tuple[tuple[int, int, int], ...]:
    """Evenly spaced hues, as OpenPose draws: neighbouring limbs are easy to tell apart."""
    import colorsys

    out = []
    for i in range(N_LIMBS):
        r, g, b = colorsys.hsv_to_rgb(i / N_LIMBS, 1.0, 1.0)
        out.append((int(r * 255), int(g * 255), int(b * 255)))
    return tuple(out)


LIMB_COLOURS = _limb_colours()

# Index of each joint's mirror image (left <-> right); the person's own sides.
MIRROR = tuple(J[n.replace("r_", "@").replace("l_", "r_").replace("@", "l_")] for n in JOINTS)

DERIVED_CONFIDENCE = 0.5
# A hand point lies this far beyond the wrist, as a fraction of the forearm.
HAND_EXTENSION = 0.25


def _empty(shape_prefix) -> tuple[np.ndarray, np.ndarray]:
    return (np.zeros((*shape_prefix, N_JOINTS, 2), np.float32), np.zeros((*shape_prefix, N_JOINTS), np.float32))


def _midpoint(kp, cf, a, b, out_kp, out_cf, dst):
    """Joint ``dst`` as the midpoint of source joints a and b, present only if both are."""
    both = (cf[..., a] > 0) & (cf[..., b] > 0)
    out_kp[..., dst, :] = np.where(both[..., None], (kp[..., a, :] + kp[..., b, :]) / 2, 0)
    out_cf[..., dst] = np.where(both, np.minimum(cf[..., a], cf[..., b]) * DERIVED_CONFIDENCE, 0)


def derive_hands(kp: np.ndarray, cf: np.ndarray, only_missing: bool = True) -> None:
    """Fill missing hand joints by extending the forearm past the wrist (in place)."""
    for elbow, wrist, hand in (("r_elbow", "r_wrist", "r_hand"), ("l_elbow", "l_wrist", "l_hand")):
        e, w, h = J[elbow], J[wrist], J[hand]
        ok = (cf[..., e] > 0) & (cf[..., w] > 0)
        if only_missing:
            ok &= cf[..., h] <= 0
        pos = kp[..., w, :] + HAND_EXTENSION * (kp[..., w, :] - kp[..., e, :])
        kp[..., h, :] = np.where(ok[..., None], pos, kp[..., h, :])
        cf[..., h] = np.where(ok, np.minimum(cf[..., e], cf[..., w]) * DERIVED_CONFIDENCE, cf[..., h])


def _clean(kp: np.ndarray, cf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cf = np.clip(np.nan_to_num(cf, nan=0.0), 0.0, 1.0).astype(np.float32)
    bad = ~np.isfinite(kp).all(-1)
    cf[bad] = 0
    kp = np.where((cf > 0)[..., None], np.nan_to_num(kp), 0).astype(np.float32)
    return kp, cf


def _split(points: np.ndarray, n: int, name: str) -> tuple[np.ndarray, np.ndarray]:
    points = np.asarray(points, np.float32)
    if points.shape[-2:] not in ((n, 3), (n, 2)):
        raise ValueError(f"{name} keypoints must have shape (..., {n}, 2 or 3), got {points.shape}")
    xy = points[..., :2]
    conf = points[..., 2] if points.shape[-1] == 3 else np.ones(points.shape[:-1], np.float32)
    return xy, conf


# OpenPose BODY_25 indices of the joints beyond the first 15 (which coincide with ours).
_BODY25_EXTRA = {"r_ear": 17, "l_ear": 18, "r_big_toe": 22, "l_big_toe": 19}
# OpenPose hand model: the four finger roots (MCP joints); their mean is the hand point.
_HAND_MCP = (5, 9, 13, 17)


def from_body25(
    body: np.ndarray, right_hand: np.ndarray | None = None, left_hand: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """OpenPose BODY_25 (..., 25, 3) [x, y, c] (+ optional hands (..., 21, 3))."""
    xy, c = _split(body, 25, "BODY_25")
    kp, cf = _empty(xy.shape[:-2])
    kp[..., :15, :], cf[..., :15] = xy[..., :15, :], c[..., :15]
    for name, idx in _BODY25_EXTRA.items():
        kp[..., J[name], :], cf[..., J[name]] = xy[..., idx, :], c[..., idx]
    for hand, name in ((right_hand, "r_hand"), (left_hand, "l_hand")):
        if hand is None:
            continue
        hxy, hc = _split(hand, 21, "hand")
        roots_c = hc[..., _HAND_MCP]
        seen = (roots_c > 0).sum(-1)
        w = np.where(roots_c > 0, 1.0, 0.0)
        mean = (hxy[..., _HAND_MCP, :] * w[..., None]).sum(-2) / np.maximum(seen, 1)[..., None]
        ok = seen >= 2
        kp[..., J[name], :] = np.where(ok[..., None], mean, 0)
        cf[..., J[name]] = np.where(ok, (roots_c * w).sum(-1) / np.maximum(seen, 1), 0)
    kp, cf = _clean(kp, cf)
    derive_hands(kp, cf)
    return kp, cf


def to_body25(kp: np.ndarray, cf: np.ndarray) -> np.ndarray:
    """Our 21 joints back to BODY_25 (..., 25, 3); joints BODY_25 has and we lack are 0."""
    out = np.zeros((*kp.shape[:-2], 25, 3), np.float32)
    out[..., :15, :2], out[..., :15, 2] = kp[..., :15, :], cf[..., :15]
    for name, idx in _BODY25_EXTRA.items():
        out[..., idx, :2], out[..., idx, 2] = kp[..., J[name], :], cf[..., J[name]]
    return out


_COCO = {
    "nose": 0,
    "l_ear": 3,
    "r_ear": 4,
    "l_shoulder": 5,
    "r_shoulder": 6,
    "l_elbow": 7,
    "r_elbow": 8,
    "l_wrist": 9,
    "r_wrist": 10,
    "l_hip": 11,
    "r_hip": 12,
    "l_knee": 13,
    "r_knee": 14,
    "l_ankle": 15,
    "r_ankle": 16,
}


def from_coco17(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """COCO-17 (..., 17, 2|3), as in AIST++; neck/mid-hip/hands derived, toes missing."""
    xy, c = _split(points, 17, "COCO-17")
    kp, cf = _empty(xy.shape[:-2])
    for name, idx in _COCO.items():
        kp[..., J[name], :], cf[..., J[name]] = xy[..., idx, :], c[..., idx]
    kp, cf = _clean(kp, cf)
    _midpoint(kp, cf, J["r_shoulder"], J["l_shoulder"], kp, cf, J["neck"])
    _midpoint(kp, cf, J["r_hip"], J["l_hip"], kp, cf, J["mid_hip"])
    cf[..., J["mid_hip"]] /= DERIVED_CONFIDENCE  # the hip midpoint is what OpenPose itself uses
    derive_hands(kp, cf)
    return kp, cf


_MEDIAPIPE = {
    "nose": 0,
    "l_ear": 7,
    "r_ear": 8,
    "l_shoulder": 11,
    "r_shoulder": 12,
    "l_elbow": 13,
    "r_elbow": 14,
    "l_wrist": 15,
    "r_wrist": 16,
    "l_hip": 23,
    "r_hip": 24,
    "l_knee": 25,
    "r_knee": 26,
    "l_ankle": 27,
    "r_ankle": 28,
    "l_big_toe": 31,
    "r_big_toe": 32,
}
_MEDIAPIPE_HAND = {"l_hand": (17, 19), "r_hand": (18, 20)}  # pinky and index knuckles


def from_mediapipe33(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MediaPipe Pose (..., 33, 2|3) with pixel x, y and visibility as confidence."""
    xy, c = _split(points, 33, "MediaPipe-33")
    kp, cf = _empty(xy.shape[:-2])
    for name, idx in _MEDIAPIPE.items():
        kp[..., J[name], :], cf[..., J[name]] = xy[..., idx, :], c[..., idx]
    for name, (a, b) in _MEDIAPIPE_HAND.items():
        kp[..., J[name], :] = (xy[..., a, :] + xy[..., b, :]) / 2
        cf[..., J[name]] = np.minimum(c[..., a], c[..., b])
    kp, cf = _clean(kp, cf)
    _midpoint(kp, cf, J["r_shoulder"], J["l_shoulder"], kp, cf, J["neck"])
    _midpoint(kp, cf, J["r_hip"], J["l_hip"], kp, cf, J["mid_hip"])
    cf[..., J["mid_hip"]] /= DERIVED_CONFIDENCE
    return kp, cf


# --- body-centred normalization ------------------------------------------------------

TORSO_TO_HEIGHT = 3.3  # standing height is about 3.3 neck-to-mid-hip lengths


def body_scale(kp: np.ndarray, cf: np.ndarray) -> float:
    """Robust body height in pixels for a (T, 21, 2) sequence (or one (21, 2) pose)."""
    kp = kp.reshape(-1, N_JOINTS, 2)
    cf = cf.reshape(-1, N_JOINTS)
    ok = (cf[:, J["neck"]] > 0) & (cf[:, J["mid_hip"]] > 0)
    if not ok.any():
        raise ValueError("cannot measure body size: no frame has both neck and mid hip")
    torso = np.linalg.norm(kp[ok, J["neck"]] - kp[ok, J["mid_hip"]], axis=-1)
    return float(np.median(torso) * TORSO_TO_HEIGHT)


def body_centre(kp: np.ndarray, cf: np.ndarray) -> np.ndarray:
    """Median mid-hip position (2,) over the sequence."""
    kp = kp.reshape(-1, N_JOINTS, 2)
    cf = cf.reshape(-1, N_JOINTS)
    ok = cf[:, J["mid_hip"]] > 0
    if not ok.any():
        raise ValueError("cannot find body centre: no frame has a mid hip")
    return np.median(kp[ok, J["mid_hip"]], axis=0).astype(np.float32)


def normalize(
    kp: np.ndarray, cf: np.ndarray, centre: np.ndarray | None = None, scale: float | None = None
) -> tuple[np.ndarray, np.ndarray, float]:
    """Pixels -> body-centred units (height 1, mid hip at 0, y down). Missing joints stay 0.

    One centre and scale for the whole sequence, so travel and size changes survive.
    Returns (normalized keypoints, centre, scale) for ``denormalize``.
    """
    centre = body_centre(kp, cf) if centre is None else np.asarray(centre, np.float32)
    scale = body_scale(kp, cf) if scale is None else float(scale)
    out = (kp - centre) / scale
    return np.where((cf > 0)[..., None], out, 0).astype(np.float32), centre, scale


def denormalize(kp: np.ndarray, centre: np.ndarray, scale: float) -> np.ndarray:
    return (np.asarray(kp, np.float32) * scale + np.asarray(centre, np.float32)).astype(np.float32)


def mirror(kp: np.ndarray, cf: np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray]:
    """Flip left-right in an image of ``width`` pixels, swapping left and right joints.

    Keypoints are in pixel-index coordinates (pixel i's centre at x = i, as OpenCV draws),
    so x -> width - 1 - x: the mirrored pose lines up with ``np.fliplr`` of its frame."""
    out = kp[..., MIRROR, :].copy()
    out[..., 0] = np.where(cf[..., MIRROR] > 0, (width - 1) - out[..., 0], 0)
    return out, cf[..., MIRROR].copy()


# A standing pose in a 1 x 1 box (x right, y down), feet at y = 1: a neutral body to draw.
STANDING_POSE = {
    "nose": (0.5, 0.08),
    "neck": (0.5, 0.2),
    "r_shoulder": (0.4, 0.2),
    "r_elbow": (0.36, 0.36),
    "r_wrist": (0.34, 0.5),
    "l_shoulder": (0.6, 0.2),
    "l_elbow": (0.64, 0.36),
    "l_wrist": (0.66, 0.5),
    "mid_hip": (0.5, 0.52),
    "r_hip": (0.44, 0.52),
    "r_knee": (0.43, 0.76),
    "r_ankle": (0.42, 0.98),
    "l_hip": (0.56, 0.52),
    "l_knee": (0.57, 0.76),
    "l_ankle": (0.58, 0.98),
    "r_ear": (0.47, 0.07),
    "l_ear": (0.53, 0.07),
    "r_hand": (0.335, 0.54),
    "l_hand": (0.665, 0.54),
    "r_big_toe": (0.4, 1.0),
    "l_big_toe": (0.6, 1.0),
}
