"""Checks of ``prepare`` on real people (skipped where the data or MediaPipe is absent).

1. PCK@0.1 (of the person's box size) of the MediaPipe backend against the COCO ground
   truth of ../shared/data/people/000000000785.jpg (image_id 785 in test_coco.json).
2. The skeleton drawn over scikit-image's astronaut and camera photos (PNGs to look at).
3. ``prepare`` on ../shared/data/people/mmaction2_demo_skeleton.mp4 (two people),
   hybrik_taiji.mp4 (one man, 17 s) and a harder clip made from it (4x faster, each frame the
   mean of 4: real motion blur, 320 px wide): frames kept, second chances, speed, identity
   checks in source pixels (largest hip jump between frames, torso colour distance to the
   first frame), and an overlay contact sheet and video of mmaction2.

    python benchmarks/prepare.py [--data ../shared/data/people] [--out /tmp/d2v_prepare]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from generator.contract.poses import PoseSequence  # noqa: E402
from generator.contract.skeleton import J  # noqa: E402
from renderer.labelmap import draw_skeleton  # noqa: E402
from renderer.detect.backends import MediaPipeBackend, mediapipe_available  # noqa: E402

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "people"
# COCO-17 index of each of our joints that COCO annotates (COCO has eyes, we have none)
COCO_OF = {
    "nose": 0,
    "l_ear": 3,
    "r_ear": 4,
    "l_shoulder": 5,
    "r_shoulder": 6,
    "l_elbow": 7,
    "r_elbow": 8,
    "l_wrist": 9,
    "r_wrist": 10,
    "l_hip": 11,
    "r_hip": 12,
    "l_knee": 13,
    "r_knee": 14,
    "l_ankle": 15,
    "r_ankle": 16,
}


def rgb(path: Path) -> np.ndarray:
    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)


def save(path: Path, image: np.ndarray) -> None:
    cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))


def overlay(image: np.ndarray, person) -> np.ndarray:
    out = image.copy()
    h, w = out.shape[:2]
    draw_skeleton(
        person.keypoints,
        np.where(person.confidence >= 0.3, person.confidence, 0),
        (w, h),
        image=out,
        width=max(2, int(round(max(h, w) / 160))),
    )
    return out


def pck_coco(data: Path, out: Path, backend: MediaPipeBackend) -> list[tuple[str, str]]:
    image_path, ann_path = data / "000000000785.jpg", data / "test_coco.json"
    if not image_path.is_file() or not ann_path.is_file():
        return [("PCK COCO 785", "skipped (data absent)")]
    ann = [a for a in json.loads(ann_path.read_text())["annotations"] if a["image_id"] == 785]
    gt = np.asarray(max(ann, key=lambda a: a["area"])["keypoints"], np.float32).reshape(17, 3)
    bx, by, bw, bh = max(ann, key=lambda a: a["area"])["bbox"]
    image = rgb(image_path)
    t = time.perf_counter()
    people = backend.detect(image)
    ms = (time.perf_counter() - t) * 1000
    if not people:
        return [("PCK COCO 785", "no person detected")]
    # the detection that overlaps the annotated person most
    person = min(people, key=lambda p: abs(p.keypoints[J["mid_hip"]] - (bx + bw / 2, by + bh / 2)).sum())
    save(out / "coco785_skeleton.png", overlay(image, person))
    rows = []
    for alpha in (0.1, 0.05):
        thresh = alpha * max(bw, bh)
        hits = total = 0
        for name, c in COCO_OF.items():
            if gt[c, 2] > 0:
                total += 1
                found = person.confidence[J[name]] > 0
                hits += int(found and np.linalg.norm(person.keypoints[J[name]] - gt[c, :2]) <= thresh)
        rows.append((f"PCK@{alpha} COCO 785 ({total} joints, box {max(bw, bh):.0f} px)", f"{hits / total:.3f}"))
    err = [np.linalg.norm(person.keypoints[J[n]] - gt[c, :2]) for n, c in COCO_OF.items() if gt[c, 2] > 0]
    rows.append(("mean joint error COCO 785 (px)", f"{np.mean(err):.1f}"))
    rows.append(("MediaPipe still image, 640x425 (ms)", f"{ms:.0f}"))
    return rows


def skimage_photos(out: Path, backend: MediaPipeBackend) -> list[tuple[str, str]]:
    try:
        from skimage import data as skdata
    except ImportError:
        return [("skimage photos", "skipped (scikit-image absent)")]
    rows = []
    for name in ("astronaut", "camera"):
        image = getattr(skdata, name)()
        if image.ndim == 2:
            image = np.repeat(image[..., None], 3, -1)
        people = backend.detect(image)
        if not people:
            rows.append((f"{name}: people found", "0"))
            continue
        save(out / f"{name}_skeleton.png", overlay(image, people[0]))
        conf = people[0].confidence
        rows.append((f"{name}: people found / joints with conf >= 0.5", f"{len(people)} / {(conf >= 0.5).sum()}"))
    return rows


def fast_blurred(video: Path, out: Path, speed: int = 4, width: int = 320) -> Path:
    """A harder clip from a real one: ``speed`` times faster, each frame the mean of ``speed``
    source frames (real motion blur), shrunk to ``width`` pixels (a small, fast dancer)."""
    from renderer.video import VideoWriter, read_video, video_info

    info = video_info(video)
    path = out / f"{video.stem}_fast{speed}_blur_{width}.mp4"
    buf, writer = [], None
    for frame in read_video(video):
        h = int(round(frame.shape[0] * width / frame.shape[1] / 2) * 2)
        buf.append(cv2.resize(frame, (width, h), interpolation=cv2.INTER_AREA).astype(np.float32))
        if len(buf) == speed:
            if writer is None:
                writer = VideoWriter(path, info["fps"], (width, h)).__enter__()
            writer.write(np.mean(buf, 0).round().astype(np.uint8))
            buf = []
    writer.__exit__(None, None, None)
    return path


def prepare_clip(video: Path, out: Path, sheet: bool = False) -> list[tuple[str, str]]:
    """prepare on one clip: frames kept, what was left out, second chances, and identity
    checks in source pixels (a zooming crop moves): the largest hip jump between consecutive
    source frames in body heights, and the largest torso colour distance to the first frame."""
    from renderer.crop import to_frame
    from renderer.video import VideoWriter
    from renderer.detect.tracking import appearance_distance, torso_histogram
    from renderer.detect.backends import Person
    from train.data.prepare import prepare_dancer

    name = video.stem
    dancer = out / f"{name}_dancer"
    if dancer.exists():
        import shutil

        shutil.rmtree(dancer)
    wall, cpu = time.perf_counter(), time.process_time()
    meta = prepare_dancer(video, dancer, progress=False)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    seq = PoseSequence.load(dancer / "poses.npz")
    boxes = np.asarray(meta["crop_boxes"], np.float32)
    size = meta["size"][0]
    src_kp = np.stack([to_frame(k, b, size) for k, b in zip(seq.keypoints, boxes)])
    frames = [rgb(dancer / "frames" / f"{k:06d}.png") for k in range(len(seq))]
    hips = src_kp[:, J["mid_hip"]]
    height = np.median(np.linalg.norm(src_kp[:, J["neck"]] - hips, axis=-1)) * 3.3
    src = np.asarray(meta["source_frames"])
    consecutive = np.diff(src) == 1
    jumps = np.linalg.norm(np.diff(hips, axis=0), axis=-1)[consecutive] / height
    hists = [torso_histogram(f, Person(k, c)) for f, k, c in zip(frames, seq.keypoints, seq.confidence)]
    colour = max(appearance_distance(h, hists[0]) for h in hists if h is not None)
    if sheet:
        tiles = []
        with VideoWriter(out / f"{name}_overlay.mp4", meta["fps"], seq.size) as w:
            for k, f in enumerate(frames):
                im = draw_skeleton(seq.keypoints[k], seq.confidence[k], seq.size, image=f.copy())
                w.write(im)
                if k % max(1, len(frames) // 12) == 0 and len(tiles) < 12:
                    cv2.putText(
                        im, str(meta["source_frames"][k]), (4, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 0), 2
                    )
                    tiles.append(im)
        tiles += [np.zeros_like(tiles[0])] * (-len(tiles) % 6)
        save(
            out / f"{name}_sheet.png",
            np.concatenate([np.concatenate(tiles[i : i + 6], 1) for i in range(0, len(tiles), 6)], 0),
        )
        save(out / f"{name}_background.png", np.concatenate([frames[0], rgb(dancer / "background.png")], 1))
    left = ", ".join(f"{k} {v}" for k, v in meta["frames_left_out"].items() if v) or "none"
    tr = meta["tracking"]
    return [
        (
            f"{name}: frames kept / total",
            f"{meta['frames_kept']} / {meta['frames_total']} "
            f"({meta['frames_kept'] / meta['frames_total']:.1%}; left out: {left}; "
            f"{meta['frames_filled']} filled)",
        ),
        (
            f"{name}: people tracks at the start / paint-out retries / second chances",
            f"{tr.get('people_tracks')} / {tr['painted_out_retries']} / {tr.get('second_chance', 0)}",
        ),
        (f"{name}: largest hip jump between source frames (body heights)", f"{jumps.max():.3f}"),
        (f"{name}: largest torso colour distance to frame 0", f"{colour:.3f}"),
        (
            f"{name}: crop {meta['crop_mode']}, figure extent / crop side (median)",
            f"{np.median(np.ptp(seq.keypoints[..., 1], 1)) / size:.2f}",
        ),
        (f"{name}: wall s / CPU s", f"{wall:.1f} / {cpu:.1f}"),
    ]


def prepare_videos(data: Path, out: Path) -> list[tuple[str, str]]:
    rows = []
    for clip in ("mmaction2_demo_skeleton.mp4", "hybrik_taiji.mp4"):
        video = data / clip
        if not video.is_file():
            rows.append((f"prepare {clip}", "skipped (data absent)"))
            continue
        rows += prepare_clip(video, out, sheet=clip.startswith("mmaction2"))
        if clip.startswith("hybrik"):
            rows += prepare_clip(fast_blurred(video, out), out)
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--out", type=Path, default=Path("/tmp/d2v_prepare"))
    args = ap.parse_args()
    if not mediapipe_available():
        print("MediaPipe not installed: skipping (see README, 'Your own dancer')")
        return 0
    args.out.mkdir(parents=True, exist_ok=True)
    rows = [("machine", f"{os.cpu_count()} CPU cores")]
    with MediaPipeBackend() as backend:
        rows += pck_coco(args.data, args.out, backend)
        rows += skimage_photos(args.out, backend)
    rows += prepare_videos(args.data, args.out)
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")
    print(f"pictures in {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
