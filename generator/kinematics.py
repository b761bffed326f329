"""The body as bones: a pose is 42 numbers (x0, y0, x1, y1, ...) of the 21 joints; the
kinematic tree runs from the mid hip along the contract's limbs, so a pose is also a root, 20
bone directions and 20 bone lengths, and forward kinematics turns those back into joints."""

from __future__ import annotations

import torch

from generator.contract.skeleton import J, LIMBS, N_JOINTS

POSE_DIM = 2 * N_JOINTS


def _kinematic_tree() -> tuple[tuple[int, int], ...]:
    """(parent, child) bones in an order where each parent is placed before its child,
    rooted at the mid hip (the LIMBS tree, with neck -> mid hip turned round)."""
    edges = [(a, b) for a, b in LIMBS]
    placed, order = {J["mid_hip"]}, []
    while len(order) < len(edges):
        for a, b in edges:
            if (a, b) in order or (b, a) in order:
                continue
            if a in placed:
                order.append((a, b))
                placed.add(b)
            elif b in placed:
                order.append((b, a))
                placed.add(a)
    return tuple(order)


KINEMATIC_TREE = _kinematic_tree()


def bone_lengths(pose: torch.Tensor) -> torch.Tensor:
    """(..., 42) poses -> (..., 20) lengths of the KINEMATIC_TREE bones."""
    p = pose.unflatten(-1, (N_JOINTS, 2))
    a = torch.tensor([e[0] for e in KINEMATIC_TREE], device=pose.device)
    b = torch.tensor([e[1] for e in KINEMATIC_TREE], device=pose.device)
    return (p[..., b, :] - p[..., a, :]).norm(dim=-1)


def forward_kinematics(root: torch.Tensor, directions: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Mid hip (B, T, 2), bone directions (B, T, 20, 2) (any length > 0), bone lengths (B, 20)
    -> (B, T, 42) joints; every bone keeps its length in every frame."""
    unit = directions / directions.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    joints = [None] * N_JOINTS
    joints[J["mid_hip"]] = root
    for k, (a, b) in enumerate(KINEMATIC_TREE):
        joints[b] = joints[a] + unit[:, :, k] * lengths[:, None, k, None]
    return torch.stack(joints, dim=2).flatten(2)


def bone_directions(pose: torch.Tensor) -> torch.Tensor:
    """(..., 42) poses -> (..., 20, 2) unit bone vectors along KINEMATIC_TREE."""
    p = pose.unflatten(-1, (N_JOINTS, 2))
    a = [e[0] for e in KINEMATIC_TREE]
    b = [e[1] for e in KINEMATIC_TREE]
    d = p[..., b, :] - p[..., a, :]
    return d / d.norm(dim=-1, keepdim=True).clamp_min(1e-6)
