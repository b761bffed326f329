"""Real human dance motion in the 21-joint skeleton: one loader per source, a camera that
projects 3D to 2D at any yaw, and the library of every clip under ``../shared/data``.

Every loader returns ``RealMotion`` with ``joints`` (T, 21, 3) in metres, y up. Handedness is
not assumed: the camera finds the dancer's left from the left/right joints themselves and
the facing from the feet (or, without toes, from the source's own convention), so a
left-handed capture (the ballroom set) projects the same way as a right-handed one.

Sources (see ``../shared/data/real_motion/README.md``; its facts were checked on the files):

- ballroom mocap (Tang et al. 2018), 23 points -> ``train.data.mocap``; its music and offset;
- CMU subject 5, modern dance, BVH on iClone's CC_Base rig (60 fps, cm; frame 0 a T-pose);
- AIST++ keypoints3d, COCO-17 (60 fps, cm), read by the safe pickle reader;
- G1 Moves, 30 robot bodies (60 fps, m, z up, right-handed: left hip at +x facing -y).

Joints a source lacks are derived (confidence ``DERIVED_CONFIDENCE``): hand tips past the
wrist, toes ahead of the ankle along the facing, ears and nose from the head or the neck.

It passes ~450 lines for one reason: every source's mapping, the derived joints and the camera
agree on one facing and handedness rule and are checked together (tests/test_real_motion.py);
the file formats themselves are read in ``mocap``, ``real_motion_bvh`` and ``pkl_reader``.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from generator.contract.constants import FPS
from generator.contract.errors import InputError
from generator.contract.poses import PoseSequence
from generator.contract.skeleton import DERIVED_CONFIDENCE, HAND_EXTENSION, J, N_JOINTS

UP = np.array([0.0, 1.0, 0.0])
SOURCES = ("ballroom", "cmu", "aistpp", "g1")
# The shipped generator's frame: median hip at (0.5, 0.6035) of the image, body height 0.6325
# of its height (what the default weights were trained on; see generator/weights/README.md).
LAYOUT_CENTRE = (0.5, 0.6035)
LAYOUT_HEIGHT = 0.6325
# Ballroom sequences never trained on: per dance about one in five, by the project's
# stratified split (train.data.datasets.stratified_split, seed 0, test fraction 0.2).
HELD_OUT_BALLROOM = ("DANCE_C_4", "DANCE_R_7", "DANCE_W_12", "DANCE_W_23", "DANCE_W_26", "DANCE_W_28", "DANCE_W_8")

# Body proportions for derived points, as fractions of the shoulder width (adult averages).
EAR_UP, EAR_SIDE, NOSE_UP, NOSE_FORWARD = 0.62, 0.20, 0.55, 0.25
TOE_FORWARD, TOE_DOWN = 0.45, 0.12

G1_STYLES = {
    "hiphop": (
        "StepTouch",
        "Shuffle",
        "TikTok",
        "LetsGO",
        "DWG",
        "Blunt",
        "Thrilling",
        "Woah",
        "Hype",
        "Nineties",
        "WiggleDance",
    ),
    "jazz": ("Broadway", "JazzWalk", "SingleLadies", "Sassy", "LushLife", "Disco", "Salsa"),
    "modern": ("Modern",),
}
AIST_STYLES = {
    "BR": "hiphop",
    "PO": "hiphop",
    "LO": "hiphop",
    "MH": "hiphop",
    "LH": "hiphop",
    "HO": "hiphop",
    "KR": "hiphop",
    "WA": "hiphop",
    "JS": "jazz",
    "JB": "jazz",
}


@dataclass
class RealMotion:
    name: str  # source/clip, e.g. "cmu/005_02"
    source: str  # one of SOURCES
    style: str
    fps: float
    joints: np.ndarray  # (T, 21, 3) metres (or the source's unit), y up
    confidence: np.ndarray  # (T, 21) 1 measured, DERIVED_CONFIDENCE derived
    music: Path | None = None  # the song it was danced to, where the source has it
    music_offset_s: float = 0.0  # song time of frame 0
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        j = np.asarray(self.joints, np.float64)
        if j.ndim != 3 or j.shape[1:] != (N_JOINTS, 3) or len(j) < 2:
            raise ValueError(f"{self.name}: joints must be (T >= 2, {N_JOINTS}, 3), got {j.shape}")
        if not np.isfinite(j).all():
            raise ValueError(f"{self.name}: joints hold NaN or inf")
        self.joints = j
        self.confidence = np.asarray(self.confidence, np.float32)

    @property
    def duration(self) -> float:
        return len(self.joints) / self.fps


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)


def _horizontal(v: np.ndarray) -> np.ndarray:
    return _unit(v - np.sum(v * UP, -1, keepdims=True) * UP)


def left_direction(joints: np.ndarray) -> np.ndarray:
    """(T, 3) horizontal unit vectors to the dancer's left, from the shoulders and hips."""
    j = np.asarray(joints)
    return _horizontal((j[:, J["l_shoulder"]] - j[:, J["r_shoulder"]]) + (j[:, J["l_hip"]] - j[:, J["r_hip"]]))


def _finish(joints: np.ndarray, cf: np.ndarray, forward: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Fill neck, mid hip, hands, and (where the source lacks them) toes, ears and nose."""
    out, cf = joints.copy(), cf.copy()
    sw = np.median(np.linalg.norm(out[:, J["l_shoulder"]] - out[:, J["r_shoulder"]], axis=-1))

    def derive(name, pos):
        out[:, J[name]], cf[:, J[name]] = pos, DERIVED_CONFIDENCE

    if cf[:, J["neck"]].max() == 0:
        derive("neck", (out[:, J["l_shoulder"]] + out[:, J["r_shoulder"]]) / 2)
    if cf[:, J["mid_hip"]].max() == 0:
        out[:, J["mid_hip"]] = (out[:, J["l_hip"]] + out[:, J["r_hip"]]) / 2
        cf[:, J["mid_hip"]] = 1.0
    left = left_direction(out)
    if forward is None:
        forward = np.cross(left, UP)  # right-handed, y up: left x up points ahead
    for side in ("l", "r"):
        e, w = out[:, J[f"{side}_elbow"]], out[:, J[f"{side}_wrist"]]
        derive(f"{side}_hand", w + HAND_EXTENSION * (w - e))
        if cf[:, J[f"{side}_big_toe"]].max() == 0:
            derive(f"{side}_big_toe", out[:, J[f"{side}_ankle"]] + sw * (TOE_FORWARD * forward - TOE_DOWN * UP))
    if cf[:, J["nose"]].max() == 0:
        trunk = _unit(out[:, J["neck"]] - out[:, J["mid_hip"]])
        neck = out[:, J["neck"]]
        derive("nose", neck + sw * (NOSE_UP * trunk + NOSE_FORWARD * forward))
        derive("l_ear", neck + sw * (EAR_UP * trunk + EAR_SIDE * left))
        derive("r_ear", neck + sw * (EAR_UP * trunk - EAR_SIDE * left))
    return out, cf


FEET = [J["l_ankle"], J["r_ankle"], J["l_big_toe"], J["r_big_toe"]]
FLOOR_WINDOW_S = 2.0


def level_floor(joints: np.ndarray, fps: float, window_s: float = FLOOR_WINDOW_S) -> np.ndarray:
    """Put the floor at height 0 in every frame: subtract the running median (``window_s``)
    of the lowest foot point, so a slow drift of the capture's height goes while steps,
    hops and rise and fall (shorter than the window) stay."""
    from numpy.lib.stride_tricks import sliding_window_view

    low = joints[:, FEET, 1].min(1)
    k = max(1, int(round(window_s * fps)) | 1)  # odd, centred
    padded = np.pad(low, k // 2, mode="edge")
    floor = np.median(sliding_window_view(padded, k), axis=1)
    out = joints.copy()
    out[..., 1] -= floor[:, None]
    return out


# --- sources ----------------------------------------------------------------------------


def load_ballroom_motion(root: str | os.PathLike, names: list[str] | None = None) -> list[RealMotion]:
    """The ballroom mocap (``DANCE_*`` folders under ``root``) with its music, as danced (the
    root travels); units as in the data (metres scale is irrelevant: the camera scales).
    The root track's height drifts (0.18 body heights over a median sequence, up to 0.32,
    while the feet keep their height relative to the root): ``level_floor`` takes it out."""
    from train.data.datasets import ballroom_index, read_ballroom_skeletons
    from train.data.mocap import mocap_to_joints3d

    out = []
    for seq in ballroom_index(root):
        if names is not None and seq.name not in names:
            continue
        s, c = read_ballroom_skeletons(seq.folder)
        joints, cf = mocap_to_joints3d(s, c, travel=1.0)
        if (cf == 0).all(0).any():
            joints = np.nan_to_num(joints)
        joints = level_floor(joints, seq.fps)
        out.append(
            RealMotion(
                f"ballroom/{seq.name}",
                "ballroom",
                seq.style,
                seq.fps,
                joints,
                cf,
                music=seq.folder / "audio.mp3",
                music_offset_s=seq.start_s,
                meta={"span_ratio": seq.span_ratio},
            )
        )
    return out


CMU_JOINTS = {
    "mid_hip": "CC_Base_Hip",
    "l_hip": "CC_Base_L_Thigh",
    "r_hip": "CC_Base_R_Thigh",
    "l_knee": "CC_Base_L_Calf",
    "r_knee": "CC_Base_R_Calf",
    "l_ankle": "CC_Base_L_Foot",
    "r_ankle": "CC_Base_R_Foot",
    "l_big_toe": "CC_Base_L_ToeBase",
    "r_big_toe": "CC_Base_R_ToeBase",
    "l_shoulder": "CC_Base_L_Upperarm",
    "r_shoulder": "CC_Base_R_Upperarm",
    "l_elbow": "CC_Base_L_Forearm",
    "r_elbow": "CC_Base_R_Forearm",
    "l_wrist": "CC_Base_L_Hand",
    "r_wrist": "CC_Base_R_Hand",
    "neck": "CC_Base_NeckTwist01",
}
CMU_EYES = ("CC_Base_L_Eye", "CC_Base_R_Eye")
CMU_HEAD = "CC_Base_Head"  # the skull base, ~11 cm behind the eyes
CMU_UNIT = 0.01  # centimetres
# Nose and ears in the head's own frame (left = the eye axis, forward = head joint to the eyes
# made square to it, up = forward x left), in eye spacings (~6.6 cm on this rig): the nose
# tip ~3 cm ahead of and ~4 cm below the eyeballs, the ears ~15 cm apart, ~8 cm behind them.
CMU_NOSE = (0.45, -0.65)  # (forward, up)
CMU_EAR = (1.1, -1.25, -0.3)  # (side, forward, up)


def load_cmu_bvh(path: str | os.PathLike, style: str = "modern") -> RealMotion:
    """One CMU trial on the CC_Base rig; frame 0 is dropped (the data README calls it a
    prepended T-pose; in these 19 files it is an ordinary first frame, 0.3-6 cm from frame 1,
    so dropping it costs nothing either way). Ears and nose come
    from the eyes in the head's own frame (so they follow the head when it bends back or
    turns upside down): ears behind and beside the eyes, the nose ahead and below."""
    from train.data.real_motion_bvh import BvhError, forward_kinematics, read_bvh

    path = Path(path)
    try:
        bvh = read_bvh(path)
        names = list(CMU_JOINTS.values()) + [CMU_HEAD, *CMU_EYES]
        pos, _ = forward_kinematics(bvh, names)
    except (OSError, UnicodeDecodeError, BvhError, KeyError) as err:
        raise InputError(path, f"not a CC_Base BVH ({type(err).__name__}: {err})") from None
    pos = pos[1:] * CMU_UNIT
    if len(pos) < 2:
        raise InputError(path, "fewer than 2 frames after the T-pose")
    joints = np.zeros((len(pos), N_JOINTS, 3))
    cf = np.zeros((len(pos), N_JOINTS), np.float32)
    for k, name in enumerate(CMU_JOINTS):
        joints[:, J[name]], cf[:, J[name]] = pos[:, k], 1.0
    head, eye_l, eye_r = pos[:, -3], pos[:, -2], pos[:, -1]
    mid = (eye_l + eye_r) / 2
    spacing = np.linalg.norm(eye_l - eye_r, axis=-1, keepdims=True)
    side = _unit(eye_l - eye_r)  # to the dancer's left
    ahead = mid - head
    fwd = _unit(ahead - np.sum(ahead * side, -1, keepdims=True) * side)
    up = np.cross(fwd, side)  # right-handed: forward x left = up
    nose = mid + spacing * (CMU_NOSE[0] * fwd + CMU_NOSE[1] * up)
    ears = mid + spacing * (CMU_EAR[1] * fwd + CMU_EAR[2] * up)
    for name, p in (
        ("l_ear", ears + spacing * CMU_EAR[0] * side),
        ("r_ear", ears - spacing * CMU_EAR[0] * side),
        ("nose", nose),
    ):
        joints[:, J[name]], cf[:, J[name]] = p, DERIVED_CONFIDENCE
    joints, cf = _finish(joints, cf)
    return RealMotion(f"cmu/{path.stem}", "cmu", style, bvh.fps, joints, cf)


COCO17 = (
    "nose",
    "l_eye",
    "r_eye",
    "l_ear",
    "r_ear",
    "l_shoulder",
    "r_shoulder",
    "l_elbow",
    "r_elbow",
    "l_wrist",
    "r_wrist",
    "l_hip",
    "r_hip",
    "l_knee",
    "r_knee",
    "l_ankle",
    "r_ankle",
)
AIST_FPS = 60.0
AIST_UNIT = 0.01
_AIST_NAME = re.compile(r"g([A-Z]{2})_s[A-Za-z]+_c[A-Za-z0-9]+_d\d+_m[A-Z]{2}\d+_ch\d+")


def load_aistpp(path: str | os.PathLike) -> RealMotion:
    """One AIST++ ``keypoints3d/NAME.pkl`` (COCO-17, cm, y up), through the safe pickle reader;
    ``keypoints3d_optim`` where present (the annotators' smoothed fit)."""
    from train.data.pkl_reader import PickleRefused, loads

    path = Path(path)
    m = _AIST_NAME.fullmatch(path.stem)
    try:
        obj = loads(path.read_bytes())
        kp = obj.get("keypoints3d_optim", obj.get("keypoints3d"))
        kp = np.asarray(kp, np.float64)
    except (OSError, PickleRefused, AttributeError, TypeError, ValueError) as err:
        raise InputError(path, f"not an AIST++ keypoints3d pickle ({type(err).__name__}: {err})") from None
    if kp.ndim != 3 or kp.shape[1:] != (17, 3):
        raise InputError(path, f"keypoints3d must be (T, 17, 3), got {kp.shape}")
    if not np.isfinite(kp).all():
        raise InputError(path, "keypoints3d hold NaN or inf")
    kp = kp * AIST_UNIT
    joints = np.zeros((len(kp), N_JOINTS, 3))
    cf = np.zeros((len(kp), N_JOINTS), np.float32)
    for k, name in enumerate(COCO17):
        if name in J:
            joints[:, J[name]], cf[:, J[name]] = kp[:, k], 1.0
    joints, cf = _finish(joints, cf)
    style = AIST_STYLES.get(m.group(1), "hiphop") if m else "hiphop"
    return RealMotion(
        f"aistpp/{path.stem}", "aistpp", style, AIST_FPS, joints, cf, meta={"genre": m.group(1) if m else None}
    )


# Bodies 1-6 / 7-12 are the left / right leg, 16-22 / 23-29 the left / right arm (checked on
# the geometry: the robot faces -y, its knees bend and its zero-angle forearms point that
# way, and in its right-handed z-up world the 1-6 side, +x, is then its left). The mid hip
# is the hips' midpoint as in every other source, not the pelvis body 0 (0.13 m above them).
G1_BODIES = {
    "l_hip": 2,
    "l_knee": 4,
    "l_ankle": 6,
    "r_hip": 8,
    "r_knee": 10,
    "r_ankle": 12,
    "l_shoulder": 17,
    "l_elbow": 19,
    "l_wrist": 22,
    "r_shoulder": 24,
    "r_elbow": 26,
    "r_wrist": 29,
}


def g1_style(name: str) -> str | None:
    for style, moves in G1_STYLES.items():
        if any(name.endswith("_" + m) for m in moves):
            return style
    return None


def load_g1(path: str | os.PathLike) -> RealMotion:
    """One G1 Moves clip: ``body_pos_w`` (T, 30, 3) metres, z up, right-handed."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            pos = np.asarray(z["body_pos_w"], np.float64)
            fps = float(np.asarray(z["fps"]).reshape(-1)[0]) if "fps" in z else 60.0
    except (OSError, ValueError, KeyError) as err:
        raise InputError(path, f"not a G1 Moves clip ({type(err).__name__}: {err})") from None
    if pos.ndim != 3 or pos.shape[1:] != (30, 3) or not np.isfinite(pos).all():
        raise InputError(path, f"body_pos_w must be finite (T, 30, 3), got {pos.shape}")
    pos = pos[..., [0, 2, 1]] * np.array([1.0, 1.0, -1.0])  # z up -> y up, keeping right-handed
    joints = np.zeros((len(pos), N_JOINTS, 3))
    cf = np.zeros((len(pos), N_JOINTS), np.float32)
    for name, b in G1_BODIES.items():
        joints[:, J[name]], cf[:, J[name]] = pos[:, b], 1.0
    joints, cf = _finish(joints, cf)
    style = g1_style(path.stem) or "hiphop"
    return RealMotion(f"g1/{path.stem}", "g1", style, fps, joints, cf)


def real_motion_library(root: str | os.PathLike, sources=SOURCES, log=None) -> list[RealMotion]:
    """Every clip under ``root`` (``../shared/data``: ``dance_with_music/`` for the ballroom,
    ``real_motion/{cmu_modern_dance,aistpp_sample/keypoints3d,g1_moves}``), resampled to FPS."""
    root = Path(root)
    out: list[RealMotion] = []
    if "ballroom" in sources and (root / "dance_with_music").is_dir():
        out += load_ballroom_motion(root / "dance_with_music")
    rm = root / "real_motion"
    if "cmu" in sources:
        out += [load_cmu_bvh(p) for p in sorted((rm / "cmu_modern_dance").glob("*.bvh"))]
    if "aistpp" in sources:
        out += [load_aistpp(p) for p in sorted((rm / "aistpp_sample" / "keypoints3d").glob("*.pkl"))]
    if "g1" in sources:
        out += [load_g1(p) for p in sorted((rm / "g1_moves").glob("*.npz"))]
    if not out:
        raise InputError(root, "no real motion found (expected dance_with_music/ or real_motion/)")
    out = [resample(m, FPS) for m in out]
    if log:
        log(f"{len(out)} real clips, {sum(m.duration for m in out) / 60:.1f} min")
    return out


def resample(motion: RealMotion, fps: float) -> RealMotion:
    """Linear resampling in time to ``fps`` (a no-op at the same rate)."""
    if abs(motion.fps - fps) < 1e-6:
        return motion
    t_src = np.arange(len(motion.joints)) / motion.fps
    n = max(2, int(np.floor(t_src[-1] * fps)) + 1)
    t = np.arange(n) / fps
    flat = motion.joints.reshape(len(motion.joints), -1)
    joints = np.stack([np.interp(t, t_src, flat[:, k]) for k in range(flat.shape[1])], 1)
    cf = np.stack([np.interp(t, t_src, motion.confidence[:, k]) for k in range(N_JOINTS)], 1)
    return replace(motion, fps=fps, joints=joints.reshape(n, N_JOINTS, 3), confidence=cf)


def music_segment(song, start_s: float, seconds: float | None) -> np.ndarray | None:
    """Music features (T, 36) of ``seconds`` of a loaded song (``generator.music.Music``) from
    ``start_s`` (to its end for None): the stretch a ballroom sequence was danced to. None when
    less than a second of audio is there."""
    from generator.contract.constants import SAMPLE_RATE
    from generator.music import music_features, music_from_array

    a = int(round(start_s * SAMPLE_RATE))
    b = len(song.samples) if seconds is None else a + int(round(seconds * SAMPLE_RATE))
    seg = song.samples[a:b]
    if len(seg) < SAMPLE_RATE:
        return None
    return music_features(music_from_array(seg, SAMPLE_RATE, str(song.source), min_seconds=0.0))


# --- the camera ---------------------------------------------------------------------------


def facing(motion: RealMotion, frames: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(forward, left): the mean horizontal facing and left of the clip (or its first
    ``frames``), orthonormal. Forward is the side the toes point to."""
    j = motion.joints[:frames]
    left = _unit(left_direction(j).mean(0))
    fwd = _horizontal(np.cross(left, UP)[None])[0]
    toes = (j[:, J["l_big_toe"]] - j[:, J["l_ankle"]]) + (j[:, J["r_big_toe"]] - j[:, J["r_ankle"]])
    if np.sum(toes @ fwd) < 0:
        fwd = -fwd
    return fwd, left


STANDING_FLOOR = 0.8
HEAD = [J["nose"], J["r_ear"], J["l_ear"]]


def standing_height(joints: np.ndarray) -> float:
    """Nose to ankle of the body stretched straight, from its median bone lengths: shank and
    thigh (mean of the sides), mid hip to neck, neck to nose."""

    def bone(a, b):
        return float(np.median(np.linalg.norm(joints[:, J[a]] - joints[:, J[b]], axis=-1)))

    legs = np.mean([bone(f"{s}_ankle", f"{s}_knee") + bone(f"{s}_knee", f"{s}_hip") for s in "lr"])
    return float(legs + bone("mid_hip", "neck") + bone("neck", "nose"))


def body_height(joints: np.ndarray) -> float:
    """The height the camera scales to: the median over frames of head (nose, ears) to lowest
    foot point, vertically, but no less than ``STANDING_FLOOR`` of ``standing_height``, so a
    clip danced mostly crouched or on the floor (AIST++ break: median 0.44 of it, where
    upright clips of every source give 0.86-1.2) is not drawn twice too large."""
    j = np.asarray(joints)
    extent = np.median(j[:, HEAD, 1].max(1) - j[:, FEET, 1].min(1))
    return float(max(extent, STANDING_FLOOR * standing_height(j)))


def project(
    motion: RealMotion,
    yaw_deg: float = 0.0,
    fps: float = FPS,
    size=(256, 256),
    centre=LAYOUT_CENTRE,
    height=LAYOUT_HEIGHT,
    reference_frames: int | None = None,
) -> PoseSequence:
    """Orthographic view from a camera ``yaw_deg`` around the dancer from the front (positive
    toward the dancer's left); image right is the dancer's left seen from the front. One scale
    and offset for the clip: the body height (``body_height``) is ``height`` of the image
    height, the median mid hip sits at ``centre``."""
    m = resample(motion, fps)
    fwd, left = facing(m, reference_frames)
    th = np.deg2rad(yaw_deg)
    right = np.cos(th) * left - np.sin(th) * fwd
    u = m.joints @ right
    v = -(m.joints @ UP)
    scale = height * size[1] / max(body_height(m.joints), 1e-9)
    x = (u - np.median(u[:, J["mid_hip"]])) * scale + centre[0] * size[0]
    y = (v - np.median(v[:, J["mid_hip"]])) * scale + centre[1] * size[1]
    kp = np.stack([x, y], -1).astype(np.float32)
    meta = {"source": m.name, "dataset": m.source, "yaw_deg": float(yaw_deg)}
    return PoseSequence(kp, m.confidence.astype(np.float32), fps, tuple(size), m.style, meta)
