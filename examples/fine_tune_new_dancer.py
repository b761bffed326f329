"""A new dancer from a video, with the Python API: prepare -> fine-tune the renderer.

    python examples/fine_tune_new_dancer.py --out runs/me --video my_dance.mp4 --steps 300
    python examples/fine_tune_new_dancer.py --out /tmp/ft --size 64 --steps 4   # tiny, no video needed

Without --video it first films a small drawn dancer (and writes the OpenPose JSON of her
poses, so that no pose estimator is needed). With --video and no --openpose-json it
finds the poses with MediaPipe (the 'pose' extra). The renderer starts from --init, by
default the shipped renderer/weights/default.safetensors when it is there, else from
scratch. Afterwards: dance2video make song.mp3 --dancer OUT/run/renderer.safetensors -o out.mp4
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from generator.contract.skeleton import to_body25  # noqa: E402
from renderer.video import VideoWriter  # noqa: E402
from train.data.prepare import PrepareConfig, prepare_dancer  # noqa: E402


def film_drawn_dancer(folder: Path, frames: int, size: int, fps: float = 25.0) -> tuple[Path, Path]:
    """A drawn dancer waving her arms, as a video and as OpenPose JSON (one file a frame)."""
    from train.data.synthetic.body import NEUTRAL, P, forward
    from train.data.synthetic.dancer import draw_dancer

    folder.mkdir(parents=True, exist_ok=True)
    video, json_dir = folder / "dancer.mp4", folder / "openpose"
    json_dir.mkdir(exist_ok=True)
    t = np.arange(frames)[:, None]
    q = np.repeat(NEUTRAL[None], frames, 0)
    q[:, [P["r_shoulder"]]] = 50 + 60 * np.sin(t / 4)
    q[:, [P["l_shoulder"]]] = 50 + 60 * np.cos(t / 5)
    q[:, [P["r_knee"]]] = 20 + 15 * np.sin(t / 3)
    q[:, [P["root_x"]]] = 0.08 * np.sin(t / 9)
    poses = forward(q, size=(size, size))
    with VideoWriter(video, fps, (size, size)) as w:
        for k, kp in enumerate(poses):
            w.write(draw_dancer(kp, None, "chloe", (size, size)))
            person = {"pose_keypoints_2d": to_body25(kp, np.ones(21, np.float32)).reshape(-1).tolist()}
            (json_dir / f"dancer_{k:012d}_keypoints.json").write_text(json.dumps({"people": [person]}))
    return video, json_dir


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True, help="folder for the dancer set and the run")
    ap.add_argument("--video", type=Path, help="the dancer's video (default: film a drawn dancer)")
    ap.add_argument("--openpose-json", type=Path, help="OpenPose JSON folder for --video (default: MediaPipe)")
    ap.add_argument("--init", type=Path, help="renderer weights to start from (default: the shipped ones)")
    ap.add_argument("--size", type=int, default=256, help="frame size of the set and the training")
    ap.add_argument("--steps", type=int, default=300, help="fine-tuning steps")
    ap.add_argument("--frames", type=int, default=48, help="frames of the drawn dancer (without --video)")
    ap.add_argument("--lr", type=float, default=5e-5)
    args = ap.parse_args(argv)
    from renderer.render import DEFAULT_WEIGHTS
    from train.renderer_training import RendererTrainConfig, train

    args.out.mkdir(parents=True, exist_ok=True)
    video, openpose = args.video, args.openpose_json
    if video is None:
        video, openpose = film_drawn_dancer(args.out / "source", args.frames, max(args.size, 96))
    t0 = time.perf_counter()
    meta = prepare_dancer(video, args.out / "dancer", openpose_json=openpose, config=PrepareConfig(size=args.size))
    t1 = time.perf_counter()
    print(f"prepare: {meta['frames_kept']} of {meta['frames_total']} frames kept, {t1 - t0:.1f} s")

    init = args.init if args.init is not None else (DEFAULT_WEIGHTS if DEFAULT_WEIGHTS.is_file() else None)
    every = max(1, args.steps)
    cfg = RendererTrainConfig(
        size=args.size,
        steps=args.steps,
        lr=args.lr if init is not None else 2e-4,
        save_every=every,
        sample_every=every,
        val_every=every,
    )
    weights = train(args.out / "dancer", args.out / "run", cfg, init=init, progress=sys.stderr.isatty())
    t2 = time.perf_counter()
    print(f"fine-tune from {init or 'scratch'}: {args.steps} steps, {t2 - t1:.1f} s")
    print(f"weights: {weights}")
    print(f"samples: {args.out / 'run' / 'samples'}")
    print(f"next: dance2video make song.mp3 --dancer {weights} -o out.mp4")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
