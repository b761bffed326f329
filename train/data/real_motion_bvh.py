"""A small BVH reader with forward kinematics (numpy, vectorised over frames).

Only what motion-capture files of the CMU database (retargeted to iClone's CC_Base rig) and
other plain BVH files need: a HIERARCHY of ROOT / JOINT / End Site blocks with OFFSET and
CHANNELS, then MOTION with ``Frames`` and ``Frame Time``. Rotation channels are Euler angles
in degrees applied in the order the file lists them (intrinsic: ``Zrotation Yrotation
Xrotation`` is R = Rz @ Ry @ Rx); a joint's world position is its parent's position plus the
parent's world rotation applied to (offset + its own translation channels).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

MAX_BVH_BYTES = 256 << 20  # a CMU trial is ~2 MB; a bound against a runaway file
_AXES = {"X": 0, "Y": 1, "Z": 2}


class BvhError(ValueError):
    """The text is not a BVH file this reader understands."""


@dataclass
class Bvh:
    names: list[str]  # joints in file order (End Sites are not joints)
    parents: list[int]  # index of each joint's parent, -1 for the root
    offsets: np.ndarray  # (J, 3) rest offset from the parent, file units
    channels: list[list[str]]  # per joint, e.g. ["Xposition", ..., "Zrotation", ...]
    channel_start: list[int]  # column of each joint's first channel in ``motion``
    frame_time: float  # seconds per frame
    motion: np.ndarray  # (F, total channels) float64

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"BVH has no joint named {name!r}") from None


def parse_bvh(text: str) -> Bvh:
    """Parse BVH text (see the module docstring for what is understood)."""
    tokens = text.split()
    pos = 0

    def take() -> str:
        nonlocal pos
        if pos >= len(tokens):
            raise BvhError("unexpected end of file")
        pos += 1
        return tokens[pos - 1]

    def expect(word: str) -> None:
        got = take()
        if got != word:
            raise BvhError(f"expected {word!r}, got {got!r}")

    def number(kind=float):
        got = take()
        try:
            value = kind(got)
        except ValueError:
            raise BvhError(f"expected a number, got {got!r}") from None
        if not np.isfinite(value):
            raise BvhError(f"expected a finite number, got {got!r}")
        return value

    names, parents, offsets, channels, starts = [], [], [], [], []
    n_channels = 0
    expect("HIERARCHY")
    stack: list[int] = []  # joint index per open brace; -2 marks an End Site block
    kind = take()
    if kind != "ROOT":
        raise BvhError(f"expected ROOT, got {kind!r}")
    while True:
        if kind in ("ROOT", "JOINT"):
            names.append(take())
            parents.append(next((j for j in reversed(stack) if j >= 0), -1))
            expect("{")
            stack.append(len(names) - 1)
            expect("OFFSET")
            offsets.append([number() for _ in range(3)])
            expect("CHANNELS")
            chans = [take() for _ in range(number(int))]
            bad = [c for c in chans if c[1:] not in ("position", "rotation") or c[0] not in _AXES]
            if bad:
                raise BvhError(f"unknown channel {bad[0]!r} in joint {names[-1]}")
            channels.append(chans)
            starts.append(n_channels)
            n_channels += len(chans)
        elif kind == "End":
            expect("Site")
            expect("{")
            stack.append(-2)
            expect("OFFSET")
            [number() for _ in range(3)]
        elif kind == "}":
            if not stack:
                raise BvhError("unbalanced '}'")
            stack.pop()
            if not stack:
                break
        else:
            raise BvhError(f"unexpected {kind!r} in HIERARCHY")
        kind = take()
    expect("MOTION")
    expect("Frames:")
    n_frames = number(int)
    expect("Frame")
    expect("Time:")
    frame_time = number()
    if not frame_time > 0:
        raise BvhError(f"Frame Time must be positive, got {frame_time}")
    if n_frames < 0:
        raise BvhError(f"Frames must be >= 0, got {n_frames}")
    try:
        values = np.asarray(tokens[pos : pos + n_frames * n_channels], np.float64)
    except ValueError:
        raise BvhError("MOTION holds a token that is not a number") from None
    if values.size != n_frames * n_channels:
        raise BvhError(f"MOTION holds {values.size} numbers, expected {n_frames} frames x {n_channels} channels")
    if not np.isfinite(values).all():
        raise BvhError("MOTION holds NaN or inf")
    return Bvh(
        names,
        parents,
        np.asarray(offsets, np.float64),
        channels,
        starts,
        frame_time,
        values.reshape(n_frames, n_channels),
    )


def read_bvh(path: str | os.PathLike) -> Bvh:
    path = Path(path)
    if path.stat().st_size > MAX_BVH_BYTES:
        raise BvhError(f"{path}: larger than {MAX_BVH_BYTES >> 20} MB")
    return parse_bvh(path.read_text(errors="strict"))


def _axis_rotation(axis: int, degrees: np.ndarray) -> np.ndarray:
    """(F, 3, 3) rotations by ``degrees`` about one coordinate axis (right-hand rule)."""
    a = np.deg2rad(degrees)
    c, s = np.cos(a), np.sin(a)
    r = np.zeros((len(a), 3, 3))
    i, j = (axis + 1) % 3, (axis + 2) % 3  # cyclic (y: z, x), else Ry turns the wrong way
    r[:, axis, axis] = 1.0
    r[:, i, i], r[:, j, j] = c, c
    r[:, i, j], r[:, j, i] = -s, s
    return r


def _local(bvh: Bvh, joint: int) -> tuple[np.ndarray, np.ndarray]:
    """(F, 3, 3) local rotation and (F, 3) local translation (offset + position channels)."""
    n = len(bvh.motion)
    rot = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    trans = np.broadcast_to(bvh.offsets[joint], (n, 3)).copy()
    for k, ch in enumerate(bvh.channels[joint]):
        col = bvh.motion[:, bvh.channel_start[joint] + k]
        axis = _AXES[ch[0]]
        if ch.endswith("position"):
            trans[:, axis] += col
        else:
            rot = rot @ _axis_rotation(axis, col)
    return rot, trans


def forward_kinematics(bvh: Bvh, wanted: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """World positions (F, len(wanted), 3) and rotations (F, len(wanted), 3, 3) of the named
    joints; only the joints on their chains to the root are computed."""
    idx = [bvh.index(n) for n in wanted]
    need: set[int] = set()
    for j in idx:
        while j >= 0 and j not in need:
            need.add(j)
            j = bvh.parents[j]
    world_rot: dict[int, np.ndarray] = {}
    world_pos: dict[int, np.ndarray] = {}
    for j in sorted(need):  # file order: a parent always comes before its children
        rot, trans = _local(bvh, j)
        p = bvh.parents[j]
        if p < 0:
            world_rot[j], world_pos[j] = rot, trans
        else:
            world_pos[j] = world_pos[p] + np.einsum("fij,fj->fi", world_rot[p], trans)
            world_rot[j] = world_rot[p] @ rot
    return (np.stack([world_pos[j] for j in idx], 1), np.stack([world_rot[j] for j in idx], 1))
