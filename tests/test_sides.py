"""Left is left: a pose placed by hand, its left arm (the dancer's own left, the image's right
for a dancer facing us) held straight out at known pixels and its right arm down, must come
out with the arm there, in the renderer's input and in its picture.

The references are written down here (pixels, and the limb colours of the contract's
OpenPose-style palette: limb i of 20 at hue i / 20), not drawn by the project's label code.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from generator.contract.poses import PoseSequence
from generator.contract.skeleton import JOINTS

SIZE = 256
# (x, y) pixels of a 256 x 256 frame; the left arm straight out to the image's right at y = 110
POSE = {
    "nose": (128, 86),
    "neck": (128, 110),
    "r_shoulder": (108, 110),
    "r_elbow": (100, 150),
    "r_wrist": (96, 178),
    "l_shoulder": (148, 110),
    "l_elbow": (180, 110),
    "l_wrist": (212, 110),
    "mid_hip": (128, 180),
    "r_hip": (116, 180),
    "r_knee": (114, 210),
    "r_ankle": (112, 240),
    "l_hip": (140, 180),
    "l_knee": (142, 210),
    "l_ankle": (144, 240),
    "r_ear": (122, 84),
    "l_ear": (134, 84),
    "r_hand": (95, 186),
    "l_hand": (220, 110),
    "r_big_toe": (108, 246),
    "l_big_toe": (148, 246),
}
LEFT_FOREARM = (196, 110)  # the middle of l_elbow -> l_wrist
MIRRORED_LEFT_FOREARM = (59, 110)  # where a mirrored renderer would put it (255 - x)
# The contract's limb colours: l_elbow-l_wrist is limb 9 (hue 0.45), r_elbow-r_wrist limb 5 (hue 0.25).
LEFT_FOREARM_RGB = (0, 255, 178)
RIGHT_FOREARM_RGB = (127, 255, 0)


def _pose(arm_out: bool = True) -> np.ndarray:
    kp = np.array([POSE[name] for name in JOINTS], np.float32)
    if not arm_out:  # the left arm hanging like the right one, mirrored about x = 128
        for joint, x, y in (("l_elbow", 156, 150), ("l_wrist", 160, 178), ("l_hand", 161, 186)):
            kp[JOINTS.index(joint)] = (x, y)
    return kp


@pytest.fixture(scope="module")
def renderer():
    from renderer.render import Renderer

    return Renderer.from_pretrained(device="cpu")


def test_the_renderers_input_draws_the_left_forearm_at_its_pixels_in_its_colour(renderer):
    label = renderer.label(_pose(), np.ones(len(JOINTS), np.float32), (SIZE, SIZE))[0].numpy()
    rgb = np.round((label[:3] + 1) * 127.5)  # the stick figure's channels, back to 0-255
    x, y = LEFT_FOREARM
    assert np.abs(rgb[:, y, x] - LEFT_FOREARM_RGB).max() <= 2, (
        f"at the left forearm {LEFT_FOREARM} the input holds {rgb[:, y, x]}, not the left forearm's colour"
    )
    mx, my = MIRRORED_LEFT_FOREARM
    assert rgb[:, my - 3 : my + 4, mx - 3 : mx + 4].max() == 0, "something is drawn where only a mirror puts an arm"
    # the right forearm, in its own colour, at its own place
    assert np.abs(rgb[:, 164, 98] - RIGHT_FOREARM_RGB).max() <= 2, f"right forearm: {rgb[:, 164, 98]}"


def test_the_rendered_dancer_raises_the_arm_on_the_left_side(renderer):
    """Arm out versus arm down: the pixels that change are at the hand-placed left arm, and
    nothing changes at the mirror place."""

    def frame(arm_out):
        seq = PoseSequence(np.stack([_pose(arm_out)] * 3), np.ones((3, len(JOINTS)), np.float32), 30.0, (SIZE, SIZE))
        before = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            return list(renderer.render(seq, streams=1))[-1].astype(np.int16)
        finally:
            torch.set_num_threads(before)

    changed = np.abs(frame(True) - frame(False)).max(-1) > 40
    band = slice(100, 118)  # rows of the raised arm, with room for the renderer's pose normalisation
    on_left_arm = changed[band, 170:225].mean()
    at_mirror = changed[band, 31:86].mean()
    assert on_left_arm > 0.15, f"the raised arm is not drawn where it was placed ({on_left_arm:.2f} of the box changed)"
    assert at_mirror < 0.02, f"an arm appears on the dancer's right side ({at_mirror:.2f} of the box changed)"
