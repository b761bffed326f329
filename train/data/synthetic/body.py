"""A 2D puppet: fixed bone lengths, joint angles with limits, forward kinematics to the
21-joint skeleton, feet on the floor.

A pose is a vector of ``PARAMS`` (degrees and body-height fractions). ``forward`` turns
(T, P) pose vectors into (T, 21, 2) pixel keypoints. Limb bones (arms, legs, torso, neck)
keep their length exactly; the spans across the body (shoulders, hips, ears) shorten with
``turn`` as a turning body's would on camera.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from generator.contract.skeleton import J, LIMBS, N_JOINTS

# The figure's standing height as a fraction of the image height, and where the floor is.
HEIGHT_FRACTION = 0.64
FLOOR_FRACTION = 0.93

PARAMS = (
    "root_x",  # sideways travel of the mid hip, in body heights (+ = image right)
    "lift",  # jump height above the floor, in body heights
    "lean",  # torso tilt (deg, + = top toward image right)
    "turn",  # body turn (deg): shrinks the shoulder/hip spans by cos(turn)
    "head_tilt",
    "head_turn",
    "r_shoulder",
    "r_elbow",
    "r_wrist",  # arm raise from hanging down, elbow and wrist bend
    "l_shoulder",
    "l_elbow",
    "l_wrist",
    "r_hip",
    "r_knee",
    "l_hip",
    "l_knee",  # leg spread outward and knee bend
    "r_shrug",
    "l_shrug",  # shoulder raise, in body heights
)
P = {name: i for i, name in enumerate(PARAMS)}
N_PARAMS = len(PARAMS)

# Joint limits (low, high) per parameter; forward() clips to them.
LIMITS = {
    "root_x": (-0.30, 0.30),
    "lift": (0.0, 0.16),
    "lean": (-30, 30),
    "turn": (-50, 50),
    "head_tilt": (-35, 35),
    "head_turn": (-60, 60),
    "r_shoulder": (-40, 185),
    "r_elbow": (-150, 170),
    "r_wrist": (-80, 80),
    "l_shoulder": (-40, 185),
    "l_elbow": (-150, 170),
    "l_wrist": (-80, 80),
    "r_hip": (-20, 80),
    "r_knee": (0, 130),
    "l_hip": (-20, 80),
    "l_knee": (0, 130),
    "r_shrug": (-0.01, 0.04),
    "l_shrug": (-0.01, 0.04),
}
LOW = np.array([LIMITS[n][0] for n in PARAMS], np.float64)
HIGH = np.array([LIMITS[n][1] for n in PARAMS], np.float64)

SHIN_INWARD = 15.0

NEUTRAL = np.zeros(N_PARAMS)
NEUTRAL[[P["r_shoulder"], P["l_shoulder"]]] = 12
NEUTRAL[[P["r_elbow"], P["l_elbow"]]] = -12
NEUTRAL[[P["r_hip"], P["l_hip"]]] = 5
NEUTRAL[[P["r_knee"], P["l_knee"]]] = 4

# Bones whose length forward() keeps fixed (the spans across the body are not among them).
RIGID_LIMBS = tuple(
    limb
    for limb in LIMBS
    if limb
    not in {
        (J["neck"], J["r_shoulder"]),
        (J["neck"], J["l_shoulder"]),
        (J["mid_hip"], J["r_hip"]),
        (J["mid_hip"], J["l_hip"]),
        (J["nose"], J["r_ear"]),
        (J["nose"], J["l_ear"]),
    }
)


@dataclass(frozen=True)
class Body:
    """Bone lengths in body heights (standing height = 1)."""

    torso: float = 0.300  # mid hip -> neck (skeleton.TORSO_TO_HEIGHT is 3.3)
    neck: float = 0.105  # neck -> nose
    ear_dx: float = 0.045
    ear_dy: float = 0.015  # ears sit a little above the nose
    shoulder: float = 0.115  # half shoulder width
    shoulder_drop: float = 0.025
    upper_arm: float = 0.170
    forearm: float = 0.150
    hand: float = 0.045
    hip: float = 0.060  # half hip width
    thigh: float = 0.240
    shin: float = 0.235
    foot: float = 0.045
    foot_angle: float = 35.0  # toes point down and outward (deg from straight down)

    @staticmethod
    def random(rng: np.random.Generator) -> "Body":
        """A varied but plausible body: leg, arm, torso and width ratios differ by dancer."""
        b = Body()
        leg, arm, width, torso = rng.uniform(0.93, 1.07, 4)
        return replace(
            b,
            thigh=b.thigh * leg,
            shin=b.shin * leg * rng.uniform(0.97, 1.03),
            upper_arm=b.upper_arm * arm,
            forearm=b.forearm * arm * rng.uniform(0.97, 1.03),
            shoulder=b.shoulder * width,
            hip=b.hip * width * rng.uniform(0.9, 1.1),
            torso=b.torso * torso,
            neck=b.neck * rng.uniform(0.95, 1.05),
        )

    def scaled(self, **ratios: float) -> "Body":
        return replace(self, **{k: getattr(self, k) * v for k, v in ratios.items()})


def _dir(theta_deg: np.ndarray) -> np.ndarray:
    """Unit vectors at angle theta from straight down, + toward image right: (..., 2)."""
    t = np.deg2rad(theta_deg)
    return np.stack([np.sin(t), np.cos(t)], -1)


def clip_pose(params: np.ndarray) -> np.ndarray:
    return np.clip(params, LOW, HIGH)


def forward(
    params: np.ndarray,
    body: Body = Body(),
    size: tuple[int, int] = (256, 256),
    centre_x: float | None = None,
    floor_y: float | None = None,
) -> np.ndarray:
    """(T, P) pose vectors -> (T, 21, 2) float32 pixel keypoints, lowest foot on the floor."""
    q = clip_pose(np.atleast_2d(np.asarray(params, np.float64)))
    T = len(q)
    w, h = size
    scale = HEIGHT_FRACTION * h
    centre_x = w / 2 if centre_x is None else centre_x
    floor_y = FLOOR_FRACTION * h if floor_y is None else floor_y
    col = lambda name: q[:, P[name]]
    kp = np.zeros((T, N_JOINTS, 2))
    lean, cos_turn = col("lean"), np.cos(np.deg2rad(col("turn")))
    up = -_dir(lean)  # torso axis, pointing up
    side = np.stack([-up[:, 1], up[:, 0]], -1)  # image right, perpendicular to the torso
    # Legs first, relative to the mid hip, to find how high the hip stands.
    for s, hip, knee, ankle, toe, a_hip, a_knee in (
        (-1, "r_hip", "r_knee", "r_ankle", "r_big_toe", "r_hip", "r_knee"),
        (+1, "l_hip", "l_knee", "l_ankle", "l_big_toe", "l_hip", "l_knee"),
    ):
        kp[:, J[hip]] = np.stack([s * body.hip * cos_turn, np.zeros(T)], -1)
        thigh = s * col(a_hip)
        kp[:, J[knee]] = kp[:, J[hip]] + body.thigh * _dir(thigh)
        # Seen from the front a bent knee points outward; the shin never crosses inward
        # past SHIN_INWARD degrees (legs would cross).
        shin = thigh - s * np.minimum(col(a_knee), col(a_hip) + SHIN_INWARD)
        kp[:, J[ankle]] = kp[:, J[knee]] + body.shin * _dir(shin)
        kp[:, J[toe]] = kp[:, J[ankle]] + body.foot * _dir(s * body.foot_angle + 0.3 * (shin - thigh))
    lowest = kp[:, [J["r_ankle"], J["l_ankle"], J["r_big_toe"], J["l_big_toe"]], 1].max(1)
    root = np.stack([col("root_x"), -lowest - col("lift")], -1)  # body-height units, floor at 0
    kp[:, :, :] += root[:, None, :]
    kp[:, J["mid_hip"]] = root
    neck = root + body.torso * up
    kp[:, J["neck"]] = neck
    head_up = -_dir(lean + col("head_tilt"))
    head_side = np.stack([-head_up[:, 1], head_up[:, 0]], -1)
    nose = neck + body.neck * head_up
    kp[:, J["nose"]] = nose
    head_turn = np.sin(np.deg2rad(col("turn") + col("head_turn")))
    ear_x = np.cos(np.deg2rad(col("turn") + col("head_turn")))
    for s, ear in ((-1, "r_ear"), (+1, "l_ear")):
        off = (s * body.ear_dx * ear_x - 0.8 * body.ear_dx * head_turn)[:, None] * head_side
        kp[:, J[ear]] = nose + off + body.ear_dy * head_up
    for s, sh, el, wr, hd, a_sh, a_el, a_wr, shrug in (
        (-1, "r_shoulder", "r_elbow", "r_wrist", "r_hand", "r_shoulder", "r_elbow", "r_wrist", "r_shrug"),
        (+1, "l_shoulder", "l_elbow", "l_wrist", "l_hand", "l_shoulder", "l_elbow", "l_wrist", "l_shrug"),
    ):
        shoulder = (
            neck + (s * body.shoulder * cos_turn)[:, None] * side - (body.shoulder_drop - col(shrug))[:, None] * up
        )
        kp[:, J[sh]] = shoulder
        upper = lean + s * col(a_sh)
        kp[:, J[el]] = shoulder + body.upper_arm * _dir(upper)
        fore = upper + s * col(a_el)
        kp[:, J[wr]] = kp[:, J[el]] + body.forearm * _dir(fore)
        kp[:, J[hd]] = kp[:, J[wr]] + body.hand * _dir(fore + s * col(a_wr))
    out = kp * scale
    out[..., 0] += centre_x
    out[..., 1] += floor_y
    return out.astype(np.float32)


def bone_lengths(keypoints: np.ndarray, limbs=RIGID_LIMBS) -> np.ndarray:
    """(T, L) lengths of the given bones."""
    a = np.array([limb[0] for limb in limbs])
    b = np.array([limb[1] for limb in limbs])
    return np.linalg.norm(keypoints[..., a, :] - keypoints[..., b, :], axis=-1)
