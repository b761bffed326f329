"""Real human motion in the 21-joint skeleton (``train.data.real_motion``): the BVH reader's
forward kinematics, each source's loader on tiny files written here, the camera, and (when
``../shared/data`` is present, required under CI=true) every real clip."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np
import pytest

from generator.contract.errors import InputError
from generator.contract.skeleton import DERIVED_CONFIDENCE, JOINTS, N_JOINTS, STANDING_POSE, J
from train.data.real_motion import (
    COCO17,
    HELD_OUT_BALLROOM,
    LAYOUT_CENTRE,
    LAYOUT_HEIGHT,
    SOURCES,
    STANDING_FLOOR,
    RealMotion,
    body_height,
    level_floor,
    load_aistpp,
    load_cmu_bvh,
    load_g1,
    project,
    real_motion_library,
    resample,
    standing_height,
)
from train.data.real_motion_bvh import BvhError, forward_kinematics, parse_bvh, read_bvh

# The shared data sits beside the checkout (../shared/data); DANCE2VIDEO_SHARED_DATA elsewhere.
SHARED = Path(os.environ.get("DANCE2VIDEO_SHARED_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))
STYLES = {"cha-cha", "rumba", "waltz", "modern", "hiphop", "jazz"}


# --- the BVH reader ----------------------------------------------------------------------


def chain_bvh(spine_order: str, frames: list[list[float]], frame_time: float = 0.5) -> str:
    """Root (6 channels, ZYX) -> Spine (offset 0 10 0, rotations in ``spine_order``) -> Head
    (offset 0 5 0), and Root -> Leg (offset 2 0 0, no channels of its own but rotations)."""
    rows = "\n".join(" ".join(f"{v:g}" for v in f) for f in frames)
    return f"""HIERARCHY
ROOT Root
{{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT Spine
  {{
    OFFSET 0 10 0
    CHANNELS 3 {spine_order}
    JOINT Head
    {{
      OFFSET 0 5 0
      CHANNELS 3 Zrotation Yrotation Xrotation
      End Site
      {{
        OFFSET 0 1 0
      }}
    }}
  }}
  JOINT Leg
  {{
    OFFSET 2 0 0
    CHANNELS 3 Zrotation Yrotation Xrotation
    End Site
    {{
      OFFSET 0 -10 0
    }}
  }}
}}
MOTION
Frames: {len(frames)}
Frame Time: {frame_time:g}
{rows}
"""


def test_bvh_forward_kinematics_known_rotations():
    zero = [0.0] * 15
    root_z90 = [1, 2, 3, 90, 0, 0] + [0.0] * 9  # root turned 90 deg about z
    root_y90 = [0, 0, 0, 0, 90, 0] + [0.0] * 9  # ... about y (right-hand rule)
    root_x90 = [0, 0, 0, 0, 0, 90] + [0.0] * 9
    bvh = parse_bvh(chain_bvh("Zrotation Yrotation Xrotation", [[1, 2, 3] + zero[3:], root_z90, root_y90, root_x90]))
    assert bvh.names == ["Root", "Spine", "Head", "Leg"] and bvh.parents == [-1, 0, 1, 0]
    assert bvh.fps == pytest.approx(2.0) and bvh.motion.shape == (4, 15)
    pos, rot = forward_kinematics(bvh, ["Spine", "Head", "Leg"])
    np.testing.assert_allclose(pos[0], [[1, 12, 3], [1, 17, 3], [3, 2, 3]], atol=1e-9)
    # Rz(90): y -> -x, x -> y
    np.testing.assert_allclose(pos[1], [[-9, 2, 3], [-14, 2, 3], [1, 4, 3]], atol=1e-9)
    # Ry(90): x -> -z (y is the axis: the spine stays put)
    np.testing.assert_allclose(pos[2], [[0, 10, 0], [0, 15, 0], [0, 0, -2]], atol=1e-9)
    # Rx(90): y -> z
    np.testing.assert_allclose(pos[3], [[0, 0, 10], [0, 0, 15], [2, 0, 0]], atol=1e-9)
    for r in rot.reshape(-1, 3, 3):
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(r) == pytest.approx(1.0)


def test_bvh_rotation_order_is_the_listed_order():
    # The same two angles, Z = 90 and X = 90 on the spine, in two channel orders: the listed
    # order is intrinsic, R = R(first) @ R(second) @ R(third), applied to the head's offset.
    zyx = parse_bvh(chain_bvh("Zrotation Yrotation Xrotation", [[0] * 6 + [90, 0, 90] + [0] * 6]))
    xyz = parse_bvh(chain_bvh("Xrotation Yrotation Zrotation", [[0] * 6 + [90, 0, 90] + [0] * 6]))
    head_zyx = forward_kinematics(zyx, ["Head"])[0][0, 0]
    head_xyz = forward_kinematics(xyz, ["Head"])[0][0, 0]
    np.testing.assert_allclose(head_zyx, [0, 10, 5], atol=1e-9)  # Rz(90) Rx(90) (0,5,0) = (0,0,5)
    np.testing.assert_allclose(head_xyz, [-5, 10, 0], atol=1e-9)  # Rx(90) Rz(90) (0,5,0) = (-5,0,0)
    # and a Y rotation composes with the others with its right-hand sign: Ry(90) Rx(90) (0,5,0)
    zyx_y = parse_bvh(chain_bvh("Zrotation Yrotation Xrotation", [[0] * 6 + [0, 90, 90] + [0] * 6]))
    np.testing.assert_allclose(forward_kinematics(zyx_y, ["Head"])[0][0, 0], [5, 10, 0], atol=1e-9)


def test_bvh_truncated_or_broken_text_is_a_bvh_error(tmp_path):
    text = chain_bvh("Zrotation Yrotation Xrotation", [[0.5, -1.25, 2] + [10.5] * 12, [-3] * 15])
    last = text.rstrip().rfind(" ")  # a cut inside the last number still parses
    for cut in range(0, last, 7):
        with pytest.raises(BvhError):
            parse_bvh(text[:cut])
    for bad in (
        text.replace("Frame Time: 0.5", "Frame Time: 0"),
        text.replace("10.5", "ten", 1),
        text.replace("10.5", "nan", 1),
        text.replace("OFFSET 2 0 0", "OFFSET 2 - 0"),
        text.replace("Frames: 2", "Frames: 3"),
        text.replace("ROOT", "JOINT", 1),
    ):
        with pytest.raises(BvhError):
            parse_bvh(bad)
    path = tmp_path / "short.bvh"
    path.write_text(text[: len(text) // 2])
    with pytest.raises(BvhError):
        read_bvh(path)


# --- CMU on the CC_Base rig --------------------------------------------------------------


def cc_base_bvh(root_x_cm: list[float]) -> str:
    """A tiny CC_Base rig in cm, y up, facing +z, the dancer's left at +x; one frame per
    root x position, every rotation 0."""

    def joint(name, offset, children="", end=None, kind="JOINT", channels=3):
        chans = (
            "6 Xposition Yposition Zposition Zrotation Yrotation Xrotation"
            if channels == 6
            else "3 Zrotation Yrotation Xrotation"
        )
        site = f"End Site {{ OFFSET {' '.join(map(str, end))} }}" if end else ""
        return f" {kind} {name} {{ OFFSET {' '.join(map(str, offset))} CHANNELS {chans} {children} {site} }} "

    def leg(s, x):
        return joint(
            f"CC_Base_{s}_Thigh",
            (x, -5, 0),
            joint(
                f"CC_Base_{s}_Calf",
                (0, -45, 0),
                joint(f"CC_Base_{s}_Foot", (0, -42, 0), joint(f"CC_Base_{s}_ToeBase", (0, -6, 12), end=(0, 0, 3))),
            ),
        )

    def arm(s, x):
        return joint(
            f"CC_Base_{s}_Upperarm",
            (x, -5, 0),
            joint(
                f"CC_Base_{s}_Forearm",
                (x / 18 * 28, 0, 0),
                joint(f"CC_Base_{s}_Hand", (x / 18 * 25, 0, 0), end=(x / 18 * 8, 0, 0)),
            ),
        )

    head = joint(
        "CC_Base_Head",
        (0, 10, 0),
        joint("CC_Base_L_Eye", (3.2, 2, 11), end=(0, 0, 1)) + joint("CC_Base_R_Eye", (-3.2, 2, 11), end=(0, 0, 1)),
    )
    neck = joint("CC_Base_NeckTwist01", (0, 50, 0), head + arm("L", 18) + arm("R", -18))
    root = joint("CC_Base_Hip", (0, 100, 0), leg("L", 10) + leg("R", -10) + neck, kind="ROOT", channels=6)
    n_channels = 6 + 18 * 3
    rows = "\n".join(" ".join([str(x)] + ["0"] * (n_channels - 1)) for x in root_x_cm)
    return f"HIERARCHY\n{root}\nMOTION\nFrames: {len(root_x_cm)}\nFrame Time: 0.0166667\n{rows}\n"


def test_cmu_loader_drops_frame_0_and_converts_cm_to_m(tmp_path):
    path = tmp_path / "005_99.bvh"
    path.write_text(cc_base_bvh([300.0, 0.0, 10.0]))  # frame 0 (the T-pose) stands 3 m away
    m = load_cmu_bvh(path)
    assert (m.name, m.source, m.style) == ("cmu/005_99", "cmu", "modern")
    assert m.fps == pytest.approx(60.0, rel=1e-4) and m.joints.shape == (2, N_JOINTS, 3)
    np.testing.assert_allclose(m.joints[:, J["mid_hip"]], [[0, 1.0, 0], [0.1, 1.0, 0]], atol=1e-9)
    j = m.joints[0]
    expect = {
        "l_hip": (0.10, 0.95, 0),
        "r_hip": (-0.10, 0.95, 0),
        "l_knee": (0.10, 0.50, 0),
        "l_ankle": (0.10, 0.08, 0),
        "l_big_toe": (0.10, 0.02, 0.12),
        "neck": (0, 1.5, 0),
        "l_shoulder": (0.18, 1.45, 0),
        "l_elbow": (0.46, 1.45, 0),
        "l_wrist": (0.71, 1.45, 0),
        "r_wrist": (-0.71, 1.45, 0),
    }
    for name, xyz in expect.items():
        np.testing.assert_allclose(j[J[name]], xyz, atol=1e-9, err_msg=name)
        assert m.confidence[0, J[name]] == 1.0
    eyes = np.array([0.0, 1.62, 0.11])  # the eyes' midpoint
    nose, l_ear, r_ear = j[J["nose"]], j[J["l_ear"]], j[J["r_ear"]]
    assert nose[2] > eyes[2] and nose[1] < eyes[1] and abs(nose[0]) < 1e-9  # ahead and below
    assert l_ear[0] > 0.05 > -0.05 > r_ear[0]  # beside the head
    assert l_ear[2] < eyes[2] - 0.05 and r_ear[2] < eyes[2] - 0.05  # behind the eyes
    for name in ("nose", "l_ear", "r_ear", "l_hand", "r_hand"):
        assert m.confidence[0, J[name]] == DERIVED_CONFIDENCE
    assert j[J["l_hand"], 0] > j[J["l_wrist"], 0]  # the hand past the wrist


def test_cmu_loader_refuses_a_bvh_without_the_rig(tmp_path):
    path = tmp_path / "other.bvh"
    path.write_text(chain_bvh("Zrotation Yrotation Xrotation", [[0] * 15, [0] * 15, [0] * 15]))
    with pytest.raises(InputError, match="other.bvh.*CC_Base"):
        load_cmu_bvh(path)
    path.write_text(cc_base_bvh([0.0, 1.0])[:-40])
    with pytest.raises(InputError, match="other.bvh"):
        load_cmu_bvh(path)


# --- AIST++ keypoints3d, through the safe pickle reader -----------------------------------


def standing_3d(frames: int = 20, sway: float = 0.02) -> np.ndarray:
    """The contract's standing pose as a (T, 21, 3) body in metres, y up, right-handed:
    facing +z, the dancer's left at +x, toes and nose ahead; swaying sideways."""
    p = np.array([STANDING_POSE[n] for n in JOINTS], np.float64)
    j = np.stack([(p[:, 0] - 0.5) * 1.7, (1.0 - p[:, 1]) * 1.7, np.zeros(N_JOINTS)], -1)
    j[J["l_big_toe"], 2] = j[J["r_big_toe"], 2] = 0.15
    j[J["nose"], 2] = 0.1
    out = np.repeat(j[None], frames, 0)
    out[..., 0] += sway * np.sin(np.arange(frames) / 3.0)[:, None]
    return out


def test_aistpp_pickle_loads_through_the_safe_reader(tmp_path):
    body = standing_3d(6)
    kp = (
        np.stack(
            [
                body[:, J[n]] if n in J else body[:, J["nose"]] + [0.03 * (1 if n == "l_eye" else -1), 0.03, -0.01]
                for n in COCO17
            ],
            1,
        )
        * 100.0
    )  # cm
    assert kp.shape == (6, 17, 3) and kp.dtype == np.float64
    path = tmp_path / "gJS_sBM_cAll_d01_mJS1_ch01.pkl"
    path.write_bytes(pickle.dumps({"keypoints3d": kp, "other": np.arange(3)}, protocol=2))
    m = load_aistpp(path)
    assert (m.name, m.source, m.style, m.fps) == ("aistpp/gJS_sBM_cAll_d01_mJS1_ch01", "aistpp", "jazz", 60.0)
    for k, name in enumerate(COCO17):
        if name in J:
            np.testing.assert_allclose(m.joints[:, J[name]], kp[:, k] / 100.0, atol=1e-12)
            assert (m.confidence[:, J[name]] == 1.0).all()
    for name, a, b in (("neck", "l_shoulder", "r_shoulder"), ("mid_hip", "l_hip", "r_hip")):
        np.testing.assert_allclose(m.joints[:, J[name]], (body[:, J[a]] + body[:, J[b]]) / 2, atol=1e-12)
    assert (m.confidence[:, J["neck"]] == DERIVED_CONFIDENCE).all()
    assert (m.joints[:, J["l_big_toe"], 2] > m.joints[:, J["l_ankle"], 2]).all()  # derived toes ahead
    # the annotators' fit wins where present
    path.write_bytes(pickle.dumps({"keypoints3d": kp, "keypoints3d_optim": kp + 1.0}, protocol=2))
    np.testing.assert_allclose(load_aistpp(path).joints[:, J["nose"]], (kp[:, 0] + 1.0) / 100.0)


class _Hostile:
    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_aistpp_hostile_pickle_is_refused_naming_the_file(tmp_path):
    marker = tmp_path / "owned"
    path = tmp_path / "gBR_sBM_cAll_d04_mBR2_ch08.pkl"
    path.write_bytes(pickle.dumps({"keypoints3d": _Hostile(marker)}, protocol=2))
    with pytest.raises(InputError) as err:
        load_aistpp(path)
    assert str(path) in str(err.value) and "pickle" in str(err.value)
    assert not marker.exists()
    for bad in (
        pickle.dumps([1, 2, 3], protocol=2),
        pickle.dumps({"keypoints3d": np.zeros((5, 12, 3))}, protocol=2),
        pickle.dumps({"keypoints3d": np.full((5, 17, 3), np.nan)}, protocol=2),
        b"not a pickle",
    ):
        path.write_bytes(bad)
        with pytest.raises(InputError, match=path.name):
            load_aistpp(path)


# --- G1 Moves ------------------------------------------------------------------------------

# Frame 0 of J_Dance0_StepTouch relative to the pelvis (m, z up, the robot facing -y).
G1_BODY = np.array(
    [
        [0, 0, 0],
        [0.055, 0.007, -0.108],
        [0.103, 0.013, -0.143],
        [0.126, -0.029, -0.26],
        [0.138, 0.021, -0.447],
        [0.161, 0.066, -0.743],
        [0.162, 0.07, -0.76],
        [-0.073, -0.01, -0.097],
        [-0.127, -0.017, -0.122],
        [-0.141, -0.065, -0.238],
        [-0.161, -0.023, -0.427],
        [-0.192, 0.016, -0.722],
        [-0.194, 0.019, -0.74],
        [0, 0, 0],
        [0.003, 0.005, 0.044],
        [0.003, 0.005, 0.044],
        [0.096, 0.027, 0.293],
        [0.136, 0.034, 0.291],
        [0.153, 0.036, 0.189],
        [0.161, 0.021, 0.109],
        [0.163, -0.058, 0.047],
        [0.163, -0.09, 0.027],
        [0.162, -0.127, -0.001],
        [-0.101, -0.009, 0.29],
        [-0.141, -0.016, 0.286],
        [-0.159, -0.024, 0.185],
        [-0.162, -0.042, 0.105],
        [-0.133, -0.117, 0.043],
        [-0.12, -0.146, 0.023],
        [-0.106, -0.18, -0.005],
    ]
)


def test_g1_loads_with_y_up_and_bodies_1_to_6_on_the_left(tmp_path):
    t = np.arange(8)
    pos = G1_BODY[None] + np.array([0.0, 0.0, 0.79])
    pos = pos + (0.01 * t)[:, None, None] * np.array([1.0, 0.0, 0.0])  # walking to +x
    path = tmp_path / "J_Dance4_Broadway.npz"
    np.savez(path, body_pos_w=pos.astype(np.float32), fps=np.array([60.0]))
    m = load_g1(path)
    assert (m.name, m.style, m.fps, len(m.joints)) == ("g1/J_Dance4_Broadway", "jazz", 60.0, 8)
    yup = pos[..., [0, 2, 1]] * [1, 1, -1]  # x, z, -y
    for name, body in {
        "l_hip": 2,
        "r_hip": 8,
        "l_knee": 4,
        "l_ankle": 6,
        "r_ankle": 12,
        "l_shoulder": 17,
        "r_shoulder": 24,
        "l_elbow": 19,
        "l_wrist": 22,
        "r_wrist": 29,
    }.items():
        np.testing.assert_allclose(m.joints[:, J[name]], yup[:, body], atol=1e-6, err_msg=name)
    np.testing.assert_allclose(m.joints[:, J["mid_hip"]], (yup[:, 2] + yup[:, 8]) / 2, atol=1e-6)
    j = m.joints
    assert (j[:, J["nose"], 1] > j[:, J["neck"], 1]).all() and (j[:, J["neck"], 1] > j[:, J["mid_hip"], 1]).all()
    assert (j[:, J["mid_hip"], 1] > j[:, J["l_ankle"], 1]).all()  # y is up
    assert (j[:, J["l_big_toe"], 2] > j[:, J["l_ankle"], 2]).all()  # faces +z once y is up
    kp = project(m, 0.0).keypoints
    assert (kp[:, J["l_hip"], 0] > kp[:, J["r_hip"], 0]).all()
    assert (kp[:, J["l_wrist"], 0] > kp[:, J["r_wrist"], 0]).all()
    assert kp[-1, J["mid_hip"], 0] > kp[0, J["mid_hip"], 0]  # travel to its left: image right
    np.savez(path, body_pos_w=pos[:, :29].astype(np.float32))
    with pytest.raises(InputError, match=path.name):
        load_g1(path)


# --- the camera -----------------------------------------------------------------------------


def motion(joints: np.ndarray, fps: float = 30.0, name: str = "test/standing") -> RealMotion:
    return RealMotion(name, "cmu", "modern", fps, joints, np.ones(joints.shape[:2], np.float32))


def test_project_front_view_left_on_image_right_at_layout_scale():
    size = (200, 300)
    seq = project(motion(standing_3d()), 0.0, size=size)
    kp = seq.keypoints
    assert kp.shape == (20, N_JOINTS, 2) and seq.size == size
    for a, b in (("l_shoulder", "r_shoulder"), ("l_hip", "r_hip"), ("l_ankle", "r_ankle"), ("l_hand", "r_hand")):
        assert (kp[:, J[a], 0] > kp[:, J[b], 0]).all(), a
    head = kp[:, [J["nose"], J["l_ear"], J["r_ear"]], 1].min(1)
    foot = kp[:, [J["l_ankle"], J["r_ankle"], J["l_big_toe"], J["r_big_toe"]], 1].max(1)
    assert np.median(foot - head) == pytest.approx(LAYOUT_HEIGHT * size[1], rel=1e-4)
    assert (head < kp[:, J["mid_hip"], 1]).all()  # upright, y down
    np.testing.assert_allclose(np.median(kp[:, J["mid_hip"]], 0), np.multiply(LAYOUT_CENTRE, size), atol=1e-3)


def test_project_yaw_180_mirrors_and_handedness_is_not_assumed():
    body = standing_3d()
    m = motion(body)
    cx = LAYOUT_CENTRE[0] * 256
    front, back = project(m, 0.0).keypoints, project(m, 180.0).keypoints
    np.testing.assert_allclose(back[..., 0] - cx, -(front[..., 0] - cx), atol=1e-3)
    np.testing.assert_allclose(back[..., 1], front[..., 1], atol=1e-3)
    # the same dancer captured left-handed (z flipped): the toes say where the front is
    mirrored = motion(body * [1.0, 1.0, -1.0])
    for yaw in (0.0, 30.0, -30.0, 90.0):
        np.testing.assert_allclose(project(mirrored, yaw).keypoints, project(m, yaw).keypoints, atol=1e-3)
    # positive yaw moves the camera toward the dancer's left: the nose (ahead) goes image left
    assert project(m, 60.0).keypoints[0, J["nose"], 0] < project(m, -60.0).keypoints[0, J["nose"], 0]


def test_body_height_floor_for_a_clip_danced_on_the_floor():
    body = standing_3d()
    assert body_height(body) == pytest.approx(np.median(body[:, J["l_ear"], 1] - body[:, J["l_big_toe"], 1]))
    lying = np.stack([body[..., 1], -body[..., 0], body[..., 2]], -1)  # turned 90 deg onto its side
    head = lying[:, [J["nose"], J["l_ear"], J["r_ear"]], 1].max(1)
    assert np.median(head - lying[:, [J["l_big_toe"], J["r_big_toe"]], 1].min(1)) < 0.3
    assert body_height(lying) == pytest.approx(STANDING_FLOOR * standing_height(lying))
    assert standing_height(lying) == pytest.approx(standing_height(body))


def test_resample_60_to_30_halves_the_frames():
    body = standing_3d(60)
    body[..., 1] += np.arange(60)[:, None] * 0.01  # rising 1 cm a frame
    m = motion(body, fps=60.0)
    r = resample(m, 30.0)
    assert r.fps == 30.0 and len(r.joints) == 30 and r.confidence.shape == (30, N_JOINTS)
    np.testing.assert_allclose(r.joints, body[::2], atol=1e-9)
    assert resample(m, 60.0) is m


def test_level_floor_takes_out_drift_and_keeps_hops():
    fps = 25.0
    body = standing_3d(250, sway=0.0)
    drift = np.linspace(0.0, 0.4, 250)  # the capture rising 40 cm over 10 s
    hop = np.zeros(250)
    hop[100:105] = 0.1  # a 0.2 s hop of 10 cm
    body[..., 1] += (drift + hop)[:, None]
    out = level_floor(body, fps)
    low = out[:, [J["l_big_toe"], J["r_big_toe"]], 1].min(1)
    assert np.abs(np.delete(low, np.arange(100, 105))).max() < 0.01
    assert (low[100:105] > 0.08).all()


# --- the shared data (skipped when absent, but not under CI) -------------------------------


@pytest.fixture(scope="module")
def library():
    missing = [p for p in (SHARED / "dance_with_music", SHARED / "real_motion") if not p.is_dir()]
    if missing:
        reason = f"shared data not found: {', '.join(map(str, missing))}"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"CI=true but {reason}")
        pytest.skip(reason)
    return real_motion_library(SHARED)


def test_every_source_loads_with_known_styles(library):
    assert {m.source for m in library} == set(SOURCES)
    assert {m.style for m in library} <= STYLES
    assert all(m.fps == 30.0 and m.duration > 1.0 for m in library)
    by_name = {m.name.split("/", 1)[1]: m for m in library if m.source == "ballroom"}
    held = [by_name[n] for n in HELD_OUT_BALLROOM]  # every held-out name is a real sequence
    assert {m.style for m in held} == {"cha-cha", "rumba", "waltz"}


MAIN_LIMBS = [
    (f"{s}_{a}", f"{s}_{b}")
    for s in "lr"
    for a, b in (("shoulder", "elbow"), ("elbow", "wrist"), ("hip", "knee"), ("knee", "ankle"))
]
# Measured (coefficient of variation of each main limb's 3D length over a clip, at 30 fps):
# CMU (forward kinematics) <= 0.0003, G1 <= 0.0043, AIST++ (triangulated keypoints) <= 0.048
# (median 0.016). The ballroom mocap is not rigid (0.09 median, up to 0.15) and is not held to it.
RIGID = {"cmu": 0.005, "g1": 0.01, "aistpp": 0.07}


def test_bones_are_rigid_in_3d(library):
    for m in library:
        if m.source not in RIGID:
            continue
        for a, b in MAIN_LIMBS:
            length = np.linalg.norm(m.joints[:, J[a]] - m.joints[:, J[b]], axis=-1)
            assert length.std() / length.mean() < RIGID[m.source], (m.name, a, b)


def test_real_clips_face_the_camera_upright_with_feet_on_the_floor(library):
    for m in library:
        kp = project(m, 0.0, reference_frames=30).keypoints
        first = kp[:30]
        assert np.mean(first[:, J["l_hip"], 0] > first[:, J["r_hip"], 0]) > 0.5, m.name
        assert np.mean(first[:, J["l_shoulder"], 0] - first[:, J["r_shoulder"], 0]) > 0, m.name
        assert np.mean(kp[:, J["nose"], 1] < kp[:, J["mid_hip"], 1]) > 0.5, m.name
        if m.source in ("ballroom", "g1"):  # always a foot on the floor (no jumps, no floor work)
            h = body_height(m.joints)
            low = m.joints[:, [J["l_big_toe"], J["r_big_toe"], J["l_ankle"], J["r_ankle"]], 1].min(1)
            assert np.mean(np.abs(low - np.median(low)) < 0.05 * h) > 0.9, m.name
