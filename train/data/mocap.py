"""The 23-point 3D ballroom mocap of Tang et al. 2018 ("Dance with Melody") as 21-joint 2D
poses seen by a fixed orthographic camera.

Point meanings, verified on all 37 sequences (not the data README's list, which is wrong):
rigid pairs were found by the low spread of pairwise distances over time, heights above the
floor (y up) name the levels, and the sides follow from which points move together.

    0 / 1   left / right head marker (ear level, 9-11 cm apart, the axis points sideways)
    2       lower spine (waist, ~12 cm above the hips, rigid to the head markers)
    3 / 12  left / right shoulder      4 / 13  left / right elbow
    5 / 14  left / right mid-forearm   6 / 15  left / right wrist (23-25 cm from the elbow)
    22      a marker 4.5 cm from the left wrist; 21 one on the right mid-forearm
    7 / 16  left / right hip           8 / 17  left / right knee     9 / 18  ankles
    10 / 19 left / right heel          11 / 20 left / right toe

Forward is where toes (ahead of heels in 98 % of frames), knees and wrists point. Which side
is *left* cannot come from a mirror-symmetric body; it comes from the waltz's closed hold,
where every waltz sequence turns the head toward the 3..11 side (both partners look to their
left) and, for this dancer, tilts it back with the other hand raised: the 3..11 side is the
left, so the data's axes are left-handed (x, y up, z as Unity uses). Joints 21 and 22 are
not used. The skeleton points are relative to ``center`` (the root's world position).
"""

from __future__ import annotations

import numpy as np

from generator.contract.skeleton import DERIVED_CONFIDENCE, HAND_EXTENSION, J, N_JOINTS

N_MOCAP_JOINTS = 23
NOMINAL_FPS = 25.0  # the frame unit of each sequence's config.json (song frames)

# Our joint name -> mocap point index (measured points, confidence 1).
MOCAP_INDEX = {
    "l_shoulder": 3,
    "l_elbow": 4,
    "l_wrist": 6,
    "l_hip": 7,
    "l_knee": 8,
    "l_ankle": 9,
    "l_big_toe": 11,
    "r_shoulder": 12,
    "r_elbow": 13,
    "r_wrist": 15,
    "r_hip": 16,
    "r_knee": 17,
    "r_ankle": 18,
    "r_big_toe": 20,
}
HEAD_LEFT, HEAD_RIGHT, SPINE = 0, 1, 2
HEEL_LEFT, HEEL_RIGHT = 10, 19
# The nose sits this many head-marker spacings ahead of their midpoint, and a little lower.
NOSE_FORWARD, NOSE_DOWN = 0.9, 0.25

VIEWS = {"front": 0.0, "left": 90.0, "back": 180.0, "right": 270.0}


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)


def left_directions(skeletons: np.ndarray) -> np.ndarray:
    """(T, 3) horizontal unit vectors pointing to the dancer's left (from shoulders + hips)."""
    s = np.asarray(skeletons, np.float64)
    a = (s[:, 3] - s[:, 12]) + (s[:, 7] - s[:, 16])
    a[:, 1] = 0.0
    return _unit(a)


def facing_directions(skeletons: np.ndarray) -> np.ndarray:
    """(T, 3) horizontal unit vectors the dancer faces: perpendicular to left/right, on the
    side the toes point to (the sign is checked on the data, not assumed from handedness)."""
    s = np.asarray(skeletons, np.float64)
    left = left_directions(s)
    f = np.cross(np.array([0.0, 1.0, 0.0]), left)
    toes = (s[:, 11] - s[:, HEEL_LEFT]) + (s[:, 20] - s[:, HEEL_RIGHT])
    if np.sum(np.einsum("td,td->t", f, toes)) < 0:
        f = -f
    return _unit(f)


def _reference_axes(skeletons: np.ndarray, frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Facing and left of the opening ``frames`` (mean direction), orthonormal, horizontal."""
    f = _unit(facing_directions(skeletons[:frames]).mean(0))
    left = left_directions(skeletons[:frames]).mean(0)
    left = _unit(left - np.dot(left, f) * f)
    return f, left


def _nose(s: np.ndarray, forward: np.ndarray) -> np.ndarray:
    """Ahead of the head markers' midpoint, along the body's facing with the head's own yaw."""
    ears = s[:, HEAD_RIGHT] - s[:, HEAD_LEFT]
    spacing = np.linalg.norm(ears, axis=-1, keepdims=True)
    axis = _unit(ears)
    ahead = _unit(forward - np.sum(forward * axis, -1, keepdims=True) * axis)
    mid = (s[:, HEAD_LEFT] + s[:, HEAD_RIGHT]) / 2
    return mid + spacing * (NOSE_FORWARD * ahead - NOSE_DOWN * np.array([0.0, 1.0, 0.0]))


def mocap_to_joints3d(
    skeletons: np.ndarray, center: np.ndarray | None = None, travel: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """(T, 23, 3) points (+ optional (T, 3) root track) -> (T, 21, 3) joints, (T, 21) confidence.

    ``travel`` scales the root's horizontal motion (1 = as danced, 0 = dancing on the spot);
    its vertical motion (rise and fall) is always kept.
    """
    s = np.asarray(skeletons, np.float64)
    if s.ndim != 3 or s.shape[1:] != (N_MOCAP_JOINTS, 3):
        raise ValueError(f"ballroom skeletons must have shape (T, {N_MOCAP_JOINTS}, 3), got {s.shape}")
    if len(s) == 0:
        raise ValueError("ballroom skeletons are empty (0 frames)")
    if center is not None:
        c = np.asarray(center, np.float64)
        if c.shape != (len(s), 3):
            raise ValueError(f"center must have shape ({len(s)}, 3), got {c.shape}")
        c = c - c[0]
        c[:, [0, 2]] *= travel
        s = s + c[:, None]
    out = np.zeros((len(s), N_JOINTS, 3))
    cf = np.zeros((len(s), N_JOINTS), np.float32)
    for name, idx in MOCAP_INDEX.items():
        out[:, J[name]], cf[:, J[name]] = s[:, idx], 1.0
    derived = {
        "neck": (s[:, 3] + s[:, 12]) / 2,
        "l_ear": s[:, HEAD_LEFT],
        "r_ear": s[:, HEAD_RIGHT],
        "nose": _nose(s, facing_directions(s)),
    }
    for name, pos in derived.items():
        out[:, J[name]], cf[:, J[name]] = pos, DERIVED_CONFIDENCE
    out[:, J["mid_hip"]], cf[:, J["mid_hip"]] = (s[:, 7] + s[:, 16]) / 2, 1.0
    for elbow, wrist, hand in (("l_elbow", "l_wrist", "l_hand"), ("r_elbow", "r_wrist", "r_hand")):
        out[:, J[hand]] = out[:, J[wrist]] + HAND_EXTENSION * (out[:, J[wrist]] - out[:, J[elbow]])
        cf[:, J[hand]] = DERIVED_CONFIDENCE
    bad = ~np.isfinite(out).all(-1)
    cf[bad] = 0.0
    out[bad] = 0.0
    return out, cf


def view_axes(
    skeletons: np.ndarray, view: str | float = "front", reference_frames: int = 25
) -> tuple[np.ndarray, np.ndarray]:
    """(camera direction, image-right direction), horizontal unit vectors in mocap axes.

    ``view``: "front" (the dancer faces the camera over the opening ``reference_frames``),
    "left" (camera at the dancer's left), "back", "right", or an angle in degrees from front
    towards left. Image right is the dancer's left seen from the front.
    """
    if isinstance(view, str):
        if view not in VIEWS:
            raise ValueError(f"unknown view {view!r}; use one of {sorted(VIEWS)} or an angle in degrees")
        angle = VIEWS[view]
    else:
        angle = float(view)
    f, left = _reference_axes(np.asarray(skeletons, np.float64), max(1, reference_frames))
    th = np.deg2rad(angle)
    return np.cos(th) * f + np.sin(th) * left, np.cos(th) * left - np.sin(th) * f


def project(
    joints3d: np.ndarray, conf: np.ndarray, right: np.ndarray, size: tuple[int, int] = (256, 256), margin: float = 0.08
) -> tuple[np.ndarray, float]:
    """Orthographic projection onto (right, up) scaled so every present joint of every frame
    lies inside ``size`` less ``margin`` on each side; one scale and offset for the sequence.
    Returns (keypoints (T, 21, 2) pixels x right y down, pixels per mocap unit)."""
    w, h = size
    u = joints3d @ right
    v = joints3d[..., 1]
    ok = conf > 0
    if not ok.any():
        raise ValueError("no joint is present in any frame")
    u0, u1, v0, v1 = u[ok].min(), u[ok].max(), v[ok].min(), v[ok].max()
    scale = min(w * (1 - 2 * margin) / max(u1 - u0, 1e-6), h * (1 - 2 * margin) / max(v1 - v0, 1e-6))
    x = (u - (u0 + u1) / 2) * scale + w / 2
    y = h / 2 - (v - (v0 + v1) / 2) * scale
    kp = np.stack([x, y], -1)
    return np.where(ok[..., None], kp, 0).astype(np.float32), float(scale)


def from_ballroom_mocap(
    skeletons: np.ndarray,
    size: tuple[int, int] = (256, 256),
    view: str | float = "front",
    center: np.ndarray | None = None,
    travel: float = 1.0,
    margin: float = 0.08,
) -> tuple[np.ndarray, np.ndarray]:
    """(T, 23, 3) ballroom mocap (y up) -> (keypoints (T, 21, 2) pixels, confidence (T, 21)).

    A fixed orthographic camera (``view_axes``) sees the whole sequence; the figure is scaled
    and placed so all of it fits the frame. Measured joints have confidence 1; neck, ears,
    nose and hands are derived (confidence ``DERIVED_CONFIDENCE``). With ``center`` (the
    data's (T, 3) root track) the dancer travels as danced, scaled by ``travel``.
    """
    joints, cf = mocap_to_joints3d(skeletons, center, travel)
    _, right = view_axes(skeletons, view)
    kp, _ = project(joints, cf, right, size, margin)
    return kp, cf
