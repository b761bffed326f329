"""A contact sheet of the real human motion sources in the project's 21-joint skeleton: is
every source upright, the right way round and at one scale once ``train.data.real_motion``
has loaded it and ``project`` has filmed it?

One row per (clip, yaw): ~8 evenly spaced frames of the clip drawn as the renderer's own
stick figures (``renderer.labelmap.draw_skeleton``), for a few clips of each source
(ballroom: one per dance; CMU, AIST++ and G1 Moves: two each). Each tile keeps the clip's
one scale and height (``project``: body height ``LAYOUT_HEIGHT`` of the tile, median mid hip
at ``LAYOUT_CENTRE``) but is shifted sideways to put that frame's mid hip in the middle, so a
travelling dancer stays in view. A grey line marks the clip's floor (its low feet), a pale
one ``LAYOUT_HEIGHT`` above it (where the head reaches on a median frame). The top row is the
legend: the contract's standing pose (image right = the dancer's left seen from the front).

Printed per source (every clip of it, not only those drawn): median 3D bone length per limb
in body heights and the coefficient of variation of each bone's length over time (about 0
for sources from forward kinematics or rigid mocap), and orientation checks per frame.

    python benchmarks/real_motion_sheet.py [--data ../shared/data] [--out real_motion_sheet.png]
        [--yaw 0 -30 30] [--frames 8] [--tile 150]

Without the data (or a source's folder) it says so and skips it.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the packages, in a checkout not installed

from generator.contract.skeleton import JOINTS, LIMBS, STANDING_POSE, J, N_JOINTS  # noqa: E402
from renderer.labelmap import draw_skeleton  # noqa: E402
from train.evaluation.plots import _text, hstack, labelled_rows, save_png  # noqa: E402
from train.data.real_motion import (
    FEET,
    LAYOUT_HEIGHT,
    RealMotion,
    body_height,
    facing,
    left_direction,  # noqa: E402
    load_aistpp,
    load_ballroom_motion,
    load_cmu_bvh,
    load_g1,
    project,
    resample,
    standing_height,
)

REPO = Path(__file__).resolve().parents[1]
UP = np.array([0.0, 1.0, 0.0])
# The clips drawn per source (those present; else the first ones found).
SHOWN = {
    "cmu": ("005_02", "005_06"),
    "aistpp": ("gBR_sBM_cAll_d04_mBR2_ch08", "gJS_sFM_cAll_d02_mJS4_ch09"),
    "g1": ("J_Dance1_Modern", "J_Dance5_Hype"),
}


def short(name: str) -> str:
    """A row label: AIST++ names lose their camera and music fields."""
    return re.sub(r"_cAll|_m[A-Z]{2}\d+", "", name)


def limb_name(a: int, b: int) -> str:
    return f"{JOINTS[a]}-{JOINTS[b]}"


def load_sources(data: Path) -> dict[str, list[RealMotion]]:
    """Every clip of each source present under ``data``, at the source's own frame rate."""
    rm = data / "real_motion"
    found: dict[str, list[RealMotion]] = {}
    if (data / "dance_with_music").is_dir():
        found["ballroom"] = load_ballroom_motion(data / "dance_with_music")
    for source, folder, pattern, load in (
        ("cmu", rm / "cmu_modern_dance", "*.bvh", load_cmu_bvh),
        ("aistpp", rm / "aistpp_sample" / "keypoints3d", "*.pkl", load_aistpp),
        ("g1", rm / "g1_moves", "*.npz", load_g1),
    ):
        files = sorted(folder.glob(pattern)) if folder.is_dir() else []
        if files:
            found[source] = [load(p) for p in files]
    for source in ("ballroom", "cmu", "aistpp", "g1"):
        if source not in found:
            print(f"{source}: not found under {data}, skipped")
    return found


def shown_clips(source: str, clips: list[RealMotion]) -> list[RealMotion]:
    if source == "ballroom":  # the first sequence of each dance
        out = {}
        for m in clips:
            out.setdefault(m.style, m)
        return list(out.values())
    want = [m for m in clips if m.name.split("/", 1)[1] in SHOWN.get(source, ())]
    return want or clips[:2]


# --- the sheet ---------------------------------------------------------------------------


def composite(tile: np.ndarray, kp: np.ndarray, cf: np.ndarray, size: int) -> None:
    drawn = draw_skeleton(kp, cf, (size, size))
    np.copyto(tile, drawn, where=drawn.any(-1, keepdims=True))


def clip_row(m: RealMotion, yaw: float, frames: int, size: int) -> list[np.ndarray]:
    seq = project(m, yaw, size=(size, size))
    kp, cf = seq.keypoints, seq.confidence
    lowest = kp[:, FEET, 1].max(1)  # y down: the lowest foot point
    floor = float(np.percentile(lowest, 90))
    tiles = []
    for t in np.linspace(0, len(kp) - 1, frames).round().astype(int):
        tile = np.full((size, size, 3), 255, np.uint8)
        for y, grey in ((floor, 150), (floor - LAYOUT_HEIGHT * size, 215)):
            cv2.line(tile, (0, int(round(y))), (size - 1, int(round(y))), (grey,) * 3, 1)
        p = kp[t].copy()
        p[:, 0] += size / 2 - p[J["mid_hip"], 0]
        composite(tile, p, cf[t], size)
        _text(tile, f"{t / seq.fps:.1f}s", (3, size - 5), 0.35)
        cv2.rectangle(tile, (0, 0), (size - 1, size - 1), (190, 190, 190), 1)
        tiles.append(tile)
    return tiles


def legend(size: int, width: int) -> np.ndarray:
    """The standing pose of the contract with its sides named, padded to ``width``."""
    tile = np.full((size, size, 3), 255, np.uint8)
    kp = np.array([STANDING_POSE[n] for n in JOINTS], np.float32)
    kp = (kp - [0.5, 0.0]) * size * 0.8 + [size / 2, size * 0.1]
    composite(tile, kp, np.ones(N_JOINTS, np.float32), size)
    _text(tile, "R", (8, size // 2), 0.45)
    _text(tile, "L", (size - 18, size // 2), 0.45)
    note = np.full((size, width - size - 8, 3), 255, np.uint8)
    for k, s in enumerate(
        (
            "legend: the contract's standing pose; image right = dancer's left (front view)",
            "rows: clip and camera yaw (deg from the front, + toward the dancer's left)",
            "tiles: one scale per clip, shifted to centre the mid hip; grey line = the clip's floor,",
            f"pale line = {LAYOUT_HEIGHT} tile heights above it (median head level)",
        )
    ):
        _text(note, s, (4, 22 + 20 * k), 0.45)
    return hstack([tile, note])


# --- the numbers -------------------------------------------------------------------------


def bone_stats(clips: list[RealMotion]) -> list[tuple[str, float, float, float]]:
    """(limb, median length / body height, median and max over clips of the length's CV)."""
    rows = []
    heights = [body_height(m.joints) for m in clips]
    for a, b in LIMBS:
        rel, cvs = [], []
        for m, h in zip(clips, heights):
            ok = (m.confidence[:, a] > 0) & (m.confidence[:, b] > 0)
            if ok.sum() < 2:
                continue
            length = np.linalg.norm(m.joints[ok, a] - m.joints[ok, b], axis=-1)
            rel.append(np.median(length) / h)
            cvs.append(length.std() / max(length.mean(), 1e-9))
        if rel:
            rows.append((limb_name(a, b), float(np.median(rel)), float(np.median(cvs)), float(np.max(cvs))))
    return rows


def orientation_checks(m: RealMotion) -> dict[str, float]:
    """Fractions of frames where the clip looks right, and motion extremes."""
    j = m.joints
    seq = project(m, 0.0, size=(256, 256))
    kp = seq.keypoints
    out = {
        "L sh right": np.mean(kp[:, J["l_shoulder"], 0] > kp[:, J["r_shoulder"], 0]),
        "L hip right": np.mean(kp[:, J["l_hip"], 0] > kp[:, J["r_hip"], 0]),
        "head up": np.mean(kp[:, J["nose"], 1] < kp[:, J["mid_hip"], 1]),
    }
    fwd0, left0 = facing(m)
    sign = 1.0 if np.dot(np.cross(left0, UP), fwd0) > 0 else -1.0  # the clip's handedness
    fwd = sign * np.cross(left_direction(j), UP)  # per-frame facing
    ears = (j[:, J["l_ear"]] + j[:, J["r_ear"]]) / 2
    out["nose ahead"] = np.mean(np.sum((j[:, J["nose"]] - ears) * fwd, -1) > 0)
    toes = [np.sum((j[:, J[f"{s}_big_toe"]] - j[:, J[f"{s}_ankle"]]) * fwd, -1) > 0 for s in "lr"]
    out["toes ahead"] = np.mean(toes)
    hands = [
        np.sum((j[:, J[f"{s}_hand"]] - j[:, J[f"{s}_wrist"]]) * (j[:, J[f"{s}_wrist"]] - j[:, J[f"{s}_elbow"]]), -1) > 0
        for s in "lr"
    ]
    out["hand past"] = np.mean(hands)
    h = body_height(j)
    low = j[:, FEET, 1].min(1)
    out["on floor"] = np.mean(low - np.percentile(low, 5) < 0.05 * h)
    # Root-relative joint speeds at 30 fps, body heights per frame: limb flips show as jumps.
    r = resample(m, 30.0).joints
    rel = r - r[:, J["mid_hip"]][:, None]
    step = np.linalg.norm(np.diff(rel, axis=0), axis=-1).max(1) / h
    out["p99 step"] = float(np.percentile(step, 99))
    out["jumps>0.15"] = float(np.mean(step > 0.15))
    return {k: float(v) for k, v in out.items()}


def print_tables(found: dict[str, list[RealMotion]]) -> None:
    for source, clips in found.items():
        heights = [body_height(m.joints) for m in clips]
        ratio = [h / standing_height(m.joints) for h, m in zip(heights, clips)]
        print(
            f"\n== {source}: {len(clips)} clips, {sum(m.duration for m in clips) / 60:.1f} min; "
            f"body height (train.data.real_motion.body_height, per clip) {np.min(heights):.3g}-{np.max(heights):.3g} "
            f"source units, {np.min(ratio):.2f}-{np.max(ratio):.2f} of the standing height"
        )
        print(f"  {'limb':<22}{'len/H':>7}{'CV med':>8}{'CV max':>8}")
        for name, rel, cv_med, cv_max in bone_stats(clips):
            print(f"  {name:<22}{rel:7.3f}{cv_med:8.3f}{cv_max:8.3f}")
        checks = [orientation_checks(m) for m in clips]
        keys = list(checks[0])
        print("  per-frame checks (fraction of frames; min / median over clips):")
        print("  " + "  ".join(f"{k:>11}" for k in keys))
        lo_med = [(min(c[k] for c in checks), np.median([c[k] for c in checks])) for k in keys]
        print("  " + "  ".join(f"{lo:5.2f}/{med:5.2f}" for lo, med in lo_med))
        worst = min(zip(checks, clips), key=lambda cm: cm[0]["L sh right"])
        print(f"  fewest 'L sh right' frames: {worst[1].name} ({worst[0]['L sh right']:.2f})")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default=str(REPO.parent / "shared" / "data"))
    ap.add_argument("--out", default="real_motion_sheet.png")
    ap.add_argument("--yaw", type=float, nargs="+", default=[0.0, -30.0, 30.0])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--tile", type=int, default=160, help="tile side in pixels")
    args = ap.parse_args(argv)
    data = Path(args.data)
    if not data.is_dir():
        print(f"no data at {data}: nothing to draw (skipped)")
        return 0
    found = load_sources(data)
    if not found:
        print(f"no real motion under {data}: nothing to draw (skipped)")
        return 0
    rows = []
    for source, clips in found.items():
        for m in shown_clips(source, clips):
            for yaw in args.yaw:
                rows.append((f"{short(m.name)} {yaw:+g}", clip_row(m, yaw, args.frames, args.tile)))
    label_width = 9 * max(len(r[0]) for r in rows) + 12
    grid = labelled_rows(rows, label_width=label_width)
    sheet = np.concatenate([legend(args.tile, grid.shape[1]), grid], 0)
    save_png(args.out, sheet)
    print(f"wrote {args.out} ({sheet.shape[1]}x{sheet.shape[0]} px, {len(rows)} rows)")
    print_tables(found)
    return 0


if __name__ == "__main__":
    sys.exit(main())
