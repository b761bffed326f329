"""How far and how fast the dance swings about its home pose: each joint's bend, split into its
slow swing and its quick motion, each scaled by a per-style gain for trunk, arms and legs
(``Amplitude``, ``widen``), fit by ``dance2video-train calibrate``.

A network trained on an uncertain choreography draws its poses toward the mean and makes up
the speed it is asked for with quick small motion: the shipped one moves its joints about as
fast as the dances it learned from, but its swings slower than 1 Hz reach a third to two
thirds as far as its teacher's (30 s of hiphop about the mid hip) and its motion above 2 Hz is
1.5x as large. So each joint's bend (a bone's angle to its parent bone in the image plane; a
thigh's and a bone from the mid hip: its own angle) is split about its home bend by a
zero-phase Gaussian low-pass (``SLOW_SIGMA_S``, half power near 0.5 Hz) into a slow swing and
the quick rest, and each is scaled by its part's gain (``RIGID_BONES`` keep theirs). Every
bone keeps its length and the mid hip keeps its path (the foot step, which comes after, sets
the body on its feet). A bend widened past a quarter turn from home (or past the network's
own, if further) is eased so that it never passes a half turn: an arm raised overhead stays
overhead.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import gaussian_filter1d

from generator.contract import config_check
from generator.contract.config_check import Float, List
from generator.contract.skeleton import J
from generator.feet import FEET, lower_feet
from generator.kinematics import KINEMATIC_TREE

MAX_GAIN = 4.0
SLOW_SIGMA_S = 0.27  # seconds: the low-pass that parts the slow swing from the quick motion
N_BONES = len(KINEMATIC_TREE)
_PARENT = np.array([a for a, _ in KINEMATIC_TREE])
_CHILD = np.array([b for _, b in KINEMATIC_TREE])
# A gain of its own for each part (a bone is in its child joint's part): a network that keeps
# its arms' range but loses its legs' must not swing its arms further to get its legs back.
# The hips are the legs': a pelvis tilt is a shift of weight from leg to leg.
PART_JOINTS = {
    "trunk": tuple(J[n] for n in ("neck", "nose", "r_ear", "l_ear", "r_shoulder", "l_shoulder")),
    "arms": tuple(J[n] for n in ("r_elbow", "r_wrist", "r_hand", "l_elbow", "l_wrist", "l_hand")),
    "legs": tuple(J[n] for n in ("r_hip", "l_hip", "r_knee", "r_ankle", "r_big_toe", "l_knee", "l_ankle", "l_big_toe")),
}
PARTS = tuple(PART_JOINTS)
# Bones that hold their bend: the shoulder girdle on the spine, the ears on the head, the line
# between the hips. They move with their parents (a wider lean carries the shoulders with
# it) but are not bent further: tripled, a shrug turned the shoulder line upright.
RIGID_BONES = tuple(
    k
    for k, b in enumerate(_CHILD)
    if b in {J[n] for n in ("r_shoulder", "l_shoulder", "r_ear", "l_ear", "r_hip", "l_hip")}
)
_BONE_PART = np.array([next(i for i, p in enumerate(PARTS) if b in PART_JOINTS[p]) for b in _CHILD])
_BONE_PART[list(RIGID_BONES)] = len(PARTS)  # the gain of one appended below
# Each bone's parent bone (the one ending where it starts), -1 for a bone whose angle is its
# own bend: those from the mid hip, and the thighs. Legs hang toward the floor, not off the
# line between the hips: bent from that line, a wider pelvis tilt would swing both legs out.
_OWN_ANGLE = {J["mid_hip"], J["r_hip"], J["l_hip"]}
_PARENT_BONE = np.array([-1 if a in _OWN_ANGLE else int(np.flatnonzero(_CHILD == a)[0]) for a in _PARENT])


@dataclass
class Amplitude:
    slow: np.ndarray = field(default_factory=lambda: np.ones(len(PARTS)))  # gain of the slow swing, per part
    fast: np.ndarray = field(default_factory=lambda: np.ones(len(PARTS)))  # gain of the quick motion, per part
    home: np.ndarray = field(default_factory=lambda: np.zeros(N_BONES))  # (20,) bone angles, radians, y down

    def __post_init__(self):
        self.slow, self.fast = (np.asarray(v, np.float64).reshape(len(PARTS)) for v in (self.slow, self.fast))
        self.home = np.asarray(self.home, np.float64).reshape(N_BONES)
        gains = np.concatenate([self.slow, self.fast])
        if not (np.all(gains >= 1.0 / MAX_GAIN) and np.all(gains <= MAX_GAIN)):
            raise ValueError(f"amplitude gains {gains.round(3).tolist()} are outside [{1 / MAX_GAIN}, {MAX_GAIN}]")

    @property
    def identity(self) -> bool:
        return bool(np.all(self.slow == 1.0) and np.all(self.fast == 1.0))


ONSET_S = 1.0  # a dance widens its swing over its first second: it starts from the network's own pose
_GAINS = List(List(Float(1.0 / MAX_GAIN, MAX_GAIN), len(PARTS), len(PARTS)), 1, 1024)
# a generator file's "amplitude": per style, the slow and quick gains (trunk, arms, legs) and its home pose
config_check.register_schema(
    "amplitude", {"slow": _GAINS, "fast": _GAINS, "home": List(List(Float(-4.0, 4.0), N_BONES, N_BONES), 1, 1024)}
)


def bone_angles(kp: np.ndarray) -> np.ndarray:
    """(T, 21, 2) poses -> (T, 20) angle of each KINEMATIC_TREE bone in the image plane."""
    d = kp[:, _CHILD] - kp[:, _PARENT]
    return np.arctan2(d[..., 1], d[..., 0])


def home_angles(dances: list[np.ndarray]) -> np.ndarray:
    """The circular mean bone angles (20,) over every frame of ``dances`` ((T, 21, 2) each)."""
    unit = np.concatenate([np.exp(1j * bone_angles(np.asarray(d, np.float64))) for d in dances])
    return np.angle(unit.mean(0))


def mix(table: dict, weights: np.ndarray) -> Amplitude:
    """The amplitude of a style mix from a file's table ("slow", "fast": one (3,) a style;
    "home": one (20,) a style): gains weighted, home angles a weighted circular mean."""
    w = np.asarray(weights, np.float64)
    home = np.angle((w[:, None] * np.exp(1j * np.asarray(table["home"], np.float64))).sum(0))
    # a mix of gains at the bound may pass it by a rounding error
    slow, fast = (np.clip(w @ np.asarray(table[k], np.float64), 1.0 / MAX_GAIN, MAX_GAIN) for k in ("slow", "fast"))
    return Amplitude(slow, fast, home)


def _ease(y: np.ndarray, dev: np.ndarray) -> np.ndarray:
    """Widened deviations ``y`` as they are up to a quarter turn (or the unwidened ``dev``, if
    further), beyond it eased toward a half turn."""
    limit = np.maximum(np.abs(dev), np.pi / 2)
    room = np.maximum(np.pi - limit, 1e-6)
    over = np.abs(y) - limit
    return np.where(over <= 0, y, np.sign(y) * (limit + room * np.tanh(np.maximum(over, 0.0) / room)))


def widen(kp: np.ndarray, amplitude: Amplitude, fps: float, onset_frames: int = 0, first: int = 0) -> np.ndarray:
    """(T, 21, 2) poses with each joint's bend (a bone's angle to its parent bone; the angle
    itself for a bone from the mid hip and a thigh) split into its slow swing and its quick motion about
    home, each scaled by the bone's part's gain (see the module doc): a wider trunk carries the
    arms and legs with it. Bone lengths and the mid hip's path as they were. Zero-phase: a frame
    depends on ~3 ``SLOW_SIGMA_S`` of frames either side. With ``onset_frames`` the gains rise
    from 1 over the dance's first frames (a half cosine), so its first pose stays as it was;
    ``first``: the dance's frame that ``kp[0]`` is (live passes a window of a longer dance)."""
    kp = np.asarray(kp)
    if amplitude.identity or len(kp) == 0:
        return kp.copy()
    out = kp.astype(np.float64)  # a copy: the joints are placed again from the mid hip out
    bend = np.unwrap(_bends(bone_angles(out)), axis=0)
    home = _bends(amplitude.home[None])[0]
    home = home + 2 * np.pi * np.round((bend[0] - home) / (2 * np.pi))  # the turn nearest frame 0
    dev = bend - home
    slow = gaussian_filter1d(dev, SLOW_SIGMA_S * fps, axis=0, mode="nearest")
    part = _BONE_PART
    g_slow, g_fast = np.append(amplitude.slow, 1.0)[part], np.append(amplitude.fast, 1.0)[part]
    if onset_frames > 0 and first < onset_frames:
        t = np.minimum(first + np.arange(len(kp)), onset_frames)[:, None]
        ramp = 0.5 - 0.5 * np.cos(np.pi * t / onset_frames)
        g_slow, g_fast = 1.0 + ramp * (g_slow - 1.0), 1.0 + ramp * (g_fast - 1.0)
    bend = home + _ease(g_slow * slow + g_fast * (dev - slow), dev)
    lengths = np.linalg.norm(out[:, _CHILD] - out[:, _PARENT], axis=-1)
    theta = np.zeros_like(bend)
    for k, (a, b) in enumerate(KINEMATIC_TREE):  # parents come before their children
        theta[:, k] = bend[:, k] + (theta[:, _PARENT_BONE[k]] if _PARENT_BONE[k] >= 0 else 0.0)
        out[:, b, 0] = out[:, a, 0] + lengths[:, k] * np.cos(theta[:, k])
        out[:, b, 1] = out[:, a, 1] + lengths[:, k] * np.sin(theta[:, k])
    _keep_foot_gap(out, kp)
    return out.astype(kp.dtype)


def _foot_gap(kp: np.ndarray) -> np.ndarray:
    """(T, 2) how far each foot's lowest point (ankle or toe) is above the lower foot's, kp units."""
    lowest = np.stack([np.maximum(kp[:, a, 1], kp[:, t, 1]) for _, _, a, t in FEET], 1)
    return lowest.max(1, keepdims=True) - lowest


def _keep_foot_gap(out: np.ndarray, before: np.ndarray) -> None:
    """Lower each foot (in place, the knee re-solved) that the widening lifted above the other
    further than it was: a leg swung wider reaches wider along the floor, not into the air.
    Swung out about the hip a straight leg's foot rises by its length times 1 - cos; people
    widen their stance with their knees (where the leg cannot reach that far out at that
    height, the foot comes in along the floor)."""
    lower_feet(out, _foot_gap(out) - _foot_gap(np.asarray(before, np.float64)))


def _bends(theta: np.ndarray) -> np.ndarray:
    """(T, 20) bone angles -> each bone's angle to its parent bone (a root bone's: its own)."""
    parent = np.where(_PARENT_BONE >= 0, theta[:, np.maximum(_PARENT_BONE, 0)], 0.0)
    return theta - parent
