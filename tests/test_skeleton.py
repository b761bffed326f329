"""The 21-joint skeleton: conversions on hand-made frames with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from generator.contract import skeleton as sk
from generator.contract.skeleton import J, JOINTS, LIMBS, MIRROR, N_JOINTS


def body25_frame():
    """BODY_25 joint i at (10 i + 3, 7 i + 50), confidence 0.9 (0.8 for the right wrist)."""
    body = np.zeros((25, 3), np.float32)
    body[:, 0] = 10 * np.arange(25) + 3
    body[:, 1] = 7 * np.arange(25) + 50
    body[:, 2] = 0.9
    body[4, 2] = 0.8
    return body


def hand_frame(mcp_xy, conf=0.7):
    """OpenPose hand (21, 3) whose four finger roots (5, 9, 13, 17) sit at ``mcp_xy``."""
    hand = np.zeros((21, 3), np.float32)
    for idx, xy in zip((5, 9, 13, 17), mcp_xy):
        hand[idx] = (*xy, conf)
    hand[0] = (1, 1, conf)  # the wrist is not used for the hand point
    return hand


def test_layout():
    assert len(JOINTS) == N_JOINTS == 21 and len(LIMBS) == sk.N_LIMBS == len(sk.LIMB_COLOURS) == 20
    assert JOINTS[:3] == ("nose", "neck", "r_shoulder") and JOINTS[-2:] == ("r_big_toe", "l_big_toe")
    assert len(set(sk.LIMB_COLOURS)) == 20
    assert MIRROR[J["r_wrist"]] == J["l_wrist"] and MIRROR[J["neck"]] == J["neck"]
    assert all(MIRROR[MIRROR[i]] == i for i in range(N_JOINTS))


def test_body25_known_joints():
    body = body25_frame()
    kp, cf = sk.from_body25(body)
    assert kp.shape == (21, 2) and cf.shape == (21,)
    for ours, theirs in [
        ("nose", 0),
        ("neck", 1),
        ("r_wrist", 4),
        ("mid_hip", 8),
        ("l_ankle", 14),
        ("r_ear", 17),
        ("l_ear", 18),
        ("r_big_toe", 22),
        ("l_big_toe", 19),
    ]:
        assert np.allclose(kp[J[ours]], body[theirs, :2]), ours
        assert cf[J[ours]] == pytest.approx(body[theirs, 2])
    # No hand keypoints: the hand extends the forearm by a quarter, at lowered confidence.
    r_elbow, r_wrist = body[3, :2], body[4, :2]
    assert np.allclose(kp[J["r_hand"]], r_wrist + 0.25 * (r_wrist - r_elbow))
    assert cf[J["r_hand"]] == pytest.approx(0.8 * sk.DERIVED_CONFIDENCE)


def test_body25_hands_from_hand_keypoints():
    body = body25_frame()
    right = hand_frame([(100, 200), (110, 200), (120, 210), (130, 210)])
    left = hand_frame([(300, 40), (310, 44), (0, 0), (0, 0)], conf=0.6)
    left[13, 2] = left[17, 2] = 0  # two roots unseen: mean of the two seen
    kp, cf = sk.from_body25(body, right, left)
    assert np.allclose(kp[J["r_hand"]], (115, 205)) and cf[J["r_hand"]] == pytest.approx(0.7)
    assert np.allclose(kp[J["l_hand"]], (305, 42)) and cf[J["l_hand"]] == pytest.approx(0.6)
    # Only one root seen: not enough, the forearm rule takes over.
    one = hand_frame([(5, 5)] * 4)
    one[[9, 13, 17], 2] = 0
    kp, cf = sk.from_body25(body, one, None)
    assert np.allclose(kp[J["r_hand"]], body[4, :2] + 0.25 * (body[4, :2] - body[3, :2]))


def test_body25_missing_and_nan_joints():
    body = body25_frame()
    body[22, 2] = 0  # right big toe unseen
    body[3] = (np.nan, 5, 0.9)  # right elbow NaN: treated as missing
    kp, cf = sk.from_body25(body[None])  # leading batch axis works
    assert cf[0, J["r_big_toe"]] == 0 and np.all(kp[0, J["r_big_toe"]] == 0)
    assert cf[0, J["r_elbow"]] == 0 and np.isfinite(kp).all()
    assert cf[0, J["r_hand"]] == 0  # no elbow, so no derived hand
    with pytest.raises(ValueError, match="BODY_25"):
        sk.from_body25(np.zeros((18, 3)))


def test_to_body25_round_trip():
    body = body25_frame()
    kp, cf = sk.from_body25(body)
    back = sk.to_body25(kp, cf)
    ours = list(range(15)) + [17, 18, 19, 22]
    assert np.allclose(back[ours], body[ours])
    assert np.all(back[[15, 16, 20, 21, 23, 24]] == 0)


def coco_frame():
    c = np.zeros((17, 3), np.float32)
    pts = {
        5: (60, 40),
        6: (40, 40),
        7: (70, 60),
        8: (30, 60),
        9: (72, 80),
        10: (28, 80),
        11: (56, 100),
        12: (44, 100),
        13: (57, 130),
        14: (43, 130),
        15: (58, 160),
        16: (42, 160),
        0: (50, 20),
        3: (55, 18),
        4: (45, 18),
        1: (52, 17),
        2: (48, 17),
    }
    for i, xy in pts.items():
        c[i] = (*xy, 0.8)
    c[6, 2] = 0.6
    return c


def test_coco17_derives_neck_and_mid_hip_and_lacks_toes():
    kp, cf = sk.from_coco17(coco_frame())
    assert np.allclose(kp[J["neck"]], (50, 40)) and cf[J["neck"]] == pytest.approx(0.6 * sk.DERIVED_CONFIDENCE)
    assert np.allclose(kp[J["mid_hip"]], (50, 100)) and cf[J["mid_hip"]] == pytest.approx(0.8)
    assert np.allclose(kp[J["r_shoulder"]], (40, 40)) and np.allclose(kp[J["l_ankle"]], (58, 160))
    assert np.allclose(kp[J["r_ear"]], (45, 18)) and np.allclose(kp[J["l_ear"]], (55, 18))
    assert cf[J["r_big_toe"]] == 0 and cf[J["l_big_toe"]] == 0
    assert np.allclose(kp[J["l_hand"]], np.array((72, 80)) + 0.25 * np.array((2, 20)))
    # A missing shoulder leaves the neck missing rather than guessed.
    c = coco_frame()
    c[5, 2] = 0
    kp, cf = sk.from_coco17(c)
    assert cf[J["neck"]] == 0 and np.all(kp[J["neck"]] == 0)
    # Two columns (no confidence) means every joint seen.
    kp2, cf2 = sk.from_coco17(coco_frame()[:, :2])
    assert cf2[J["nose"]] == 1.0


def test_mediapipe33():
    m = np.zeros((33, 3), np.float32)
    m[:, 0] = np.arange(33) * 2.0
    m[:, 1] = 100 - np.arange(33)
    m[:, 2] = 0.95
    kp, cf = sk.from_mediapipe33(m)
    assert np.allclose(kp[J["l_shoulder"]], m[11, :2]) and np.allclose(kp[J["r_shoulder"]], m[12, :2])
    assert np.allclose(kp[J["neck"]], (m[11, :2] + m[12, :2]) / 2)
    assert np.allclose(kp[J["mid_hip"]], (m[23, :2] + m[24, :2]) / 2)
    assert np.allclose(kp[J["l_hand"]], (m[17, :2] + m[19, :2]) / 2)
    assert np.allclose(kp[J["r_hand"]], (m[18, :2] + m[20, :2]) / 2)
    assert np.allclose(kp[J["l_big_toe"]], m[31, :2]) and np.allclose(kp[J["r_big_toe"]], m[32, :2])
    assert np.allclose(kp[J["r_ear"]], m[8, :2]) and cf[J["r_ear"]] == pytest.approx(0.95)


def test_mirror_twice_is_identity_and_matches_a_flipped_image():
    from renderer.labelmap import draw_skeleton

    kp, cf = sk.from_body25(body25_frame())
    kp = kp * 0.3 + 10
    cf[J["l_big_toe"]] = 0
    kp[J["l_big_toe"]] = 0
    m_kp, m_cf = sk.mirror(kp, cf, 128)
    assert np.allclose(m_kp[J["l_wrist"], 0], 127 - kp[J["r_wrist"], 0])
    assert m_cf[J["r_big_toe"]] == 0 and np.all(m_kp[J["r_big_toe"]] == 0)
    back_kp, back_cf = sk.mirror(m_kp, m_cf, 128)
    assert np.allclose(back_kp, kp) and np.array_equal(back_cf, cf)
    img = draw_skeleton(kp, cf, (128, 128), joints=False).astype(int)
    mirrored = draw_skeleton(m_kp, m_cf, (128, 128), joints=False).astype(int)
    # Same strokes, left and right swapped: compare the drawn pixels, not the limb colours.
    assert np.mean((img[:, ::-1].max(-1) > 0) != (mirrored.max(-1) > 0)) < 0.002


def test_normalize_round_trip():
    rng = np.random.default_rng(0)
    kp, cf = sk.from_body25(np.repeat(body25_frame()[None], 6, axis=0))
    kp = kp + rng.normal(0, 2, kp.shape).astype(np.float32)
    cf[2, J["l_knee"]] = 0
    normed, centre, scale = sk.normalize(kp, cf)
    torso = np.linalg.norm(normed[:, J["neck"]] - normed[:, J["mid_hip"]], axis=-1)
    assert np.median(torso) * sk.TORSO_TO_HEIGHT == pytest.approx(1.0, rel=1e-5)  # height 1
    assert np.allclose(np.median(normed[:, J["mid_hip"]], axis=0), 0, atol=1e-6)  # centred
    assert np.all(normed[2, J["l_knee"]] == 0)
    back = sk.denormalize(normed, centre, scale)
    assert np.allclose(back[cf > 0], kp[cf > 0], atol=1e-3)
    # An explicit centre and scale are used as given.
    n2, c2, s2 = sk.normalize(kp, cf, centre=(0, 0), scale=2.0)
    assert s2 == 2.0 and np.allclose(n2[cf > 0], kp[cf > 0] / 2)


def test_body_measures_need_a_torso():
    kp, cf = sk.from_body25(body25_frame())
    cf[J["neck"]] = 0
    with pytest.raises(ValueError, match="neck"):
        sk.body_scale(kp, cf)
    cf[J["mid_hip"]] = 0
    with pytest.raises(ValueError, match="mid hip"):
        sk.body_centre(kp, cf)
