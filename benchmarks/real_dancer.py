"""The honest protocol for a real person as the dancer (issue 16).

Prepare a real clip, fine-tune on all but its last 10 %, and judge the last 10 % (never
trained on) in the full-frame coordinates of the source video: each rendered crop is pasted
back over the room's plate where the dancer stood, so a zooming crop cannot flatter the
figures. Figures per held-out frame, averaged:

  full-frame SSIM / PSNR; PSNR and SSIM inside the person mask (the held-out frame's own
  segmentation, dilated 3 px); body-crop SSIM (the mask's box, grown 5 %); face-crop SSIM
  (a square of 0.2 body heights on the head)

against two baselines on the same frames: the room's plate alone, and the training frame
whose pose is nearest (mean joint distance in source pixels), pasted whole. Fine-tuning runs
in stages (``--minutes``, this process's CPU minutes, cumulative; each stage resumes the
last exactly), giving a quality-vs-CPU-minutes curve, from the shipped default and/or from
scratch (the same architecture, random weights). Judging is at the full-frame plate's
resolution (``prepare``'s background_full.png: the longer side 640 px by default).

    python benchmarks/real_dancer.py --video ../shared/data/people/hybrik_taiji.mp4 \\
        --work /work/runs/real_taiji [--start default,scratch] [--minutes 3,10,20,30] [--threads 1]
        [--ceiling]      # also: the real person over the plate, exact and blurred; the crop round trip
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from generator.contract.poses import PoseSequence  # noqa: E402
from generator.contract.skeleton import J  # noqa: E402
from renderer.crop import paste_back, to_frame  # noqa: E402
from renderer.detect import camera  # noqa: E402
from renderer.video import read_video  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_WEIGHTS = ROOT / "renderer" / "weights" / "default.safetensors"
HELD_OUT = 0.10
METRICS = ("full_ssim", "full_psnr", "mask_psnr", "mask_ssim", "body_ssim", "face_ssim")


# --- the held-out frames in source coordinates -------------------------------------------


class Judge:
    """The held-out frames of a dancer folder, in the source video's full-frame coordinates at
    the plate's scale: real frames, person masks, body and face boxes, the plate, and the
    nearest-training-pose frames."""

    def __init__(self, folder: Path, video: Path, held_out: float = HELD_OUT):
        self.folder = folder
        self.meta = json.loads((folder / "meta.json").read_text())
        seq = PoseSequence.load(folder / "poses.npz")
        self.size = self.meta["size"][0]
        self.boxes = np.asarray(self.meta["crop_boxes"], np.float32)
        self.scale = float(self.meta["background_full_scale"])
        n = len(seq)
        self.first_val = n - int(round(n * held_out))
        self.val = np.arange(self.first_val, n)
        self.train = np.arange(0, self.first_val)
        # poses in source pixels, one crop box a frame
        self.kp = np.stack([to_frame(seq.keypoints[t], self.boxes[t], self.size) for t in range(n)])
        self.cf = seq.confidence
        self.src = np.asarray(self.meta["source_frames"])
        self.plate = cv2.cvtColor(cv2.imread(str(folder / "background_full.png")), cv2.COLOR_BGR2RGB)
        # a stabilised folder is in its camera's reference view: frames are judged in their own
        maps = self.meta.get("camera_maps")
        self.maps = None if maps is None else camera.scaled(np.asarray(maps, np.float32), self.scale)
        self.nearest = np.array([self._nearest(t) for t in self.val])
        want = set(self.src[self.val].tolist()) | set(self.src[self.nearest].tolist())
        h, w = self.plate.shape[:2]
        frames = {}
        for i, frame in enumerate(read_video(video)):
            if i in want:
                frames[i] = cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA)
            if i >= max(want):
                break
        self.real = np.stack([frames[self.src[t]] for t in self.val])
        self.near = np.stack([frames[self.src[t]] for t in self.nearest])
        self.masks = np.stack([self._mask(t) for t in self.val])
        self.body = [self._box(m, 0.05) for m in self.masks]
        self.face = [self._face(t) for t in self.val]

    def _nearest(self, t: int) -> int:
        both = (self.cf[self.train] > 0) & (self.cf[t] > 0)
        d = np.linalg.norm(self.kp[self.train] - self.kp[t], axis=-1)
        return int(self.train[np.argmin((d * both).sum(1) / np.maximum(both.sum(1), 1))])

    def _mask(self, t: int) -> np.ndarray:
        m = cv2.imread(str(self.folder / "masks" / f"{t:06d}.png"), cv2.IMREAD_GRAYSCALE)
        if m is None:
            raise SystemExit(f"{self.folder}: masks/{t:06d}.png missing (prepare with MediaPipe)")
        full = paste_back(
            m.astype(np.float32), self.boxes[t], np.zeros(self.plate.shape[:2], np.float32), self.scale, feather=1e-3
        )
        if self.maps is not None:
            full = camera.to_source(full, self.maps[t], cv2.BORDER_CONSTANT)
        return cv2.dilate((full > 127).astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)

    @staticmethod
    def _box(mask: np.ndarray, grow: float) -> tuple[int, int, int, int]:
        ys, xs = np.nonzero(mask)
        x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
        g = grow * max(x1 - x0, y1 - y0)
        h, w = mask.shape
        return (max(int(x0 - g), 0), max(int(y0 - g), 0), min(int(x1 + g), w), min(int(y1 + g), h))

    def _face(self, t: int) -> tuple[int, int, int, int]:
        head = [J[n] for n in ("nose", "r_ear", "l_ear") if self.cf[t, J[n]] > 0]
        c = self.kp[t, head].mean(0) * self.scale
        if self.maps is not None:
            c = camera.to_source_points(c, self.maps[t])
        ok = self.cf[t] > 0
        height = np.ptp(self.kp[t, ok, 1]) * self.scale
        half = max(4.0, 0.1 * height)
        h, w = self.plate.shape[:2]
        return (max(int(c[0] - half), 0), max(int(c[1] - half), 0), min(int(c[0] + half), w), min(int(c[1] + half), h))

    def to_source(self, frames: np.ndarray) -> np.ndarray:
        """Held-out frames drawn in the camera's reference view (over the plate), each moved to
        where the camera was for that frame; unchanged for a still camera."""
        if self.maps is None:
            return frames
        return np.stack([camera.to_source(f, self.maps[t]) for f, t in zip(frames, self.val)])

    def score(self, frames: np.ndarray) -> dict[str, float]:
        """The mean of each figure over the held-out frames for (N, H, W, 3) uint8 predictions."""
        from skimage.metrics import structural_similarity

        rows = []
        for k, (pred, real) in enumerate(zip(frames, self.real)):
            ssim_full, smap = structural_similarity(real, pred, channel_axis=2, data_range=255, full=True)
            mse = ((real.astype(np.float64) - pred) ** 2).mean(-1)
            m = self.masks[k]
            crop = lambda im, b: im[b[1] : b[3], b[0] : b[2]]  # noqa: E731
            ssim_crop = lambda b: structural_similarity(
                crop(real, b),
                crop(pred, b),
                channel_axis=2,  # noqa: E731
                data_range=255,
                win_size=7,
            )
            rows.append(
                {
                    "full_ssim": ssim_full,
                    "full_psnr": 10 * np.log10(255**2 / max(mse.mean(), 1e-10)),
                    "mask_psnr": 10 * np.log10(255**2 / max(mse[m].mean(), 1e-10)),
                    "mask_ssim": float(smap.mean(-1)[m].mean()),
                    "body_ssim": ssim_crop(self.body[k]),
                    "face_ssim": ssim_crop(self.face[k]),
                }
            )
        return {key: float(np.mean([r[key] for r in rows])) for key in METRICS}


def reference_row(judge: Judge, name: str, frames: np.ndarray) -> dict:
    """A results row for frames that no training made (a baseline or a ceiling)."""
    return {"start": name, "cpu_min": 0, "steps": 0, **judge.score(frames)}


def ceiling_rows(judge: Judge) -> list[dict]:
    """What the figures can reach on these frames: the held-out frame's own person (its mask's
    pixels) over the plate, exact and blurred, and the prepared crops pasted back (the crop
    round trip). A renderer's figures sit between the baselines and these."""
    rows = []
    for sigma in (0, 1, 2, 3):
        person = [real if sigma == 0 else cv2.GaussianBlur(real, (0, 0), sigma) for real in judge.real]
        plates = judge.to_source(np.repeat(judge.plate[None], len(judge.val), 0))
        pasted = np.stack([np.where(m[..., None], p, q) for m, p, q in zip(judge.masks, person, plates)])
        rows.append(reference_row(judge, f"ceiling: real person on the plate, blur {sigma} px", pasted))
    crops = [
        cv2.cvtColor(cv2.imread(str(judge.folder / "frames" / f"{t:06d}.png")), cv2.COLOR_BGR2RGB) for t in judge.val
    ]
    trip = judge.to_source(
        np.stack([paste_back(c, judge.boxes[t], judge.plate, judge.scale) for c, t in zip(crops, judge.val)])
    )
    rows.append(reference_row(judge, "ceiling: the prepared crops pasted back", trip))
    return rows


# --- rendering the held-out frames with a trained renderer ---------------------------------


def render_held_out(weights: Path, judge: Judge, threads: int, warp_alone: bool = False) -> np.ndarray:
    """The held-out frames rendered in one temporal chain from their real poses, each pasted
    back over the full-frame plate at its crop box (``warp_alone``: no network, the nearest
    bank frame warped onto the pose over the room, as the renderer draws over it)."""
    from train.renderer_training.data import DancerFrames
    from train.renderer_training.samples import generate_sequence
    from train.renderer_training.surgery import load_init

    torch.set_num_threads(threads)
    from generator.contract.weights import load_weights
    from renderer.exemplar import ExemplarBank, split_bank
    from renderer.render import KIND

    gen, rcfg = load_init(weights)
    gen = gen.float().eval().to(memory_format=torch.channels_last)
    data = DancerFrames(judge.folder, rcfg.size, rcfg.label_mode)
    if rcfg.net.exemplar_channels:  # the bank stored in the weights, no frames excluded
        data.bank = ExemplarBank.from_state(split_bank(load_weights(weights, KIND)[0])[1], rcfg.size)
    idx = judge.val
    labels = torch.from_numpy(data.labels(idx))
    with torch.inference_mode():
        if warp_alone:
            plates = data.plate_batch(idx)
            crops = []
            for t in range(len(idx)):
                gen.plate = None if plates is None else plates[t : t + 1]
                crops.append(gen.under(labels[t : t + 1]))
            crops = torch.cat(crops)
        else:
            crops = generate_sequence(gen, labels, rcfg.net, data.plate_batch(idx))
    crops = ((crops + 1) * 127.5).clamp(0, 255).round().byte().permute(0, 2, 3, 1).numpy()
    if crops.shape[1] != judge.size:
        crops = np.stack([cv2.resize(c, (judge.size,) * 2, interpolation=cv2.INTER_LINEAR) for c in crops])
    pasted = [paste_back(c, judge.boxes[t], judge.plate, judge.scale) for c, t in zip(crops, idx)]
    return judge.to_source(np.stack(pasted))


# --- fine-tuning in stages -------------------------------------------------------------------


def train_config(args, start: str):
    from train.renderer_training.discriminators import DiscriminatorConfig
    from train.renderer_training.losses import LossConfig
    from train.renderer_training import RendererTrainConfig

    losses = LossConfig(
        gan=args.gan,
        temporal_gan=args.gan,
        figure_mse_weight=args.figure_mse_weight,
        figure_ssim_weight=args.figure_ssim_weight,
        part_weight=args.part_weight,
        face_weight=args.face_weight,
    )
    return RendererTrainConfig(
        size=args.size,
        steps=args.steps,
        lr=args.lr,
        val_fraction=HELD_OUT,
        seed=args.seed,
        exemplar_count=args.exemplar_count,
        exemplar_window_s=args.exemplar_window,
        augment=args.augment,
        budget_clock="cpu",
        save_every=10**9,
        sample_every=10**9,
        val_every=10**9,
        discriminator=DiscriminatorConfig(),
        losses=losses,
    )


def run_start(args, start: str, folder: Path, judge: Judge) -> list[dict]:
    from train.renderer_training import WEIGHTS_NAME, train
    from train.renderer_training.surgery import NetChanges, load_init

    run = args.work / f"run_{start}"
    rows, done = [], 0.0
    for minutes in args.minutes:
        cfg = train_config(args, start)
        cfg.budget_s = 60 * (minutes - done)
        resume = (run / "checkpoint.safetensors").exists()
        t0 = time.process_time()
        if start == "default":
            cfg.changes = NetChanges(exemplars=args.exemplars, face_window=args.face_window or None)
            train(folder, run, cfg, init=args.init, resume=resume, progress=False)
        else:  # the shipped architecture, random weights
            _, rcfg = load_init(args.init)
            widths = {k: v for k, v in (("ngf", args.ngf), ("ngf_local", args.ngf_local)) if v}
            cfg.net = replace(rcfg.net, **widths)
            cfg.changes = NetChanges(
                label_mode=rcfg.label_mode, exemplars=args.exemplars, face_window=args.face_window or None
            )
            train(folder, run, cfg, resume=resume, progress=False)
        done += (time.process_time() - t0) / 60
        step = int(np.loadtxt(run / "log.csv", delimiter=",", skiprows=1, usecols=0, ndmin=1)[-1])
        pred = render_held_out(run / WEIGHTS_NAME, judge, args.threads)
        row = {"start": start, "cpu_min": round(done, 1), "steps": step, **judge.score(pred)}
        rows.append(row)
        print(_row(row), flush=True)
        np.save(args.work / f"pred_{start}_{minutes:g}.npy", pred)
    if args.warp_alone:
        row = {
            "start": f"{start}: its bank's warp alone",
            "cpu_min": 0,
            "steps": 0,
            **judge.score(render_held_out(run / WEIGHTS_NAME, judge, args.threads, warp_alone=True)),
        }
        rows.append(row)
        print(_row(row), flush=True)
    return rows


def _row(r: dict) -> str:
    return (
        f"| {r['start']} | {r['cpu_min']} | {r['steps']} | "
        + " | ".join(f"{r[k]:.2f}" if "psnr" in k else f"{r[k]:.3f}" for k in METRICS)
        + " |"
    )


def strip(judge: Judge, pred: np.ndarray, path: Path, n: int = 4) -> None:
    """Held-out frames, each as real | rendered | nearest training frame, on the real body box."""
    pick = np.linspace(0, len(judge.val) - 1, n).round().astype(int)
    rows = []
    for k in pick:
        x0, y0, x1, y1 = judge.body[k]
        side = max(x1 - x0, y1 - y0)
        cx, cy = (x0 + x1) // 2, (y0 + y1) // 2
        box = (cx - side // 2, cy - side // 2, cx + side - side // 2, cy + side - side // 2)
        from renderer.detect.backends import crop_square

        tiles = [crop_square(im, box, 256)[0] for im in (judge.real[k], pred[k], judge.near[k])]
        rows.append(np.concatenate(tiles, 1))
    cv2.imwrite(str(path), cv2.cvtColor(np.concatenate(rows, 0), cv2.COLOR_RGB2BGR))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--video", type=Path, required=True)
    ap.add_argument("--work", type=Path, required=True, help="folder for the dancer, the runs and the results")
    ap.add_argument("--start", default="default", help="default, scratch or both (comma-separated)")
    ap.add_argument("--minutes", default="3,10,20,30", help="cumulative CPU minutes at which to judge")
    ap.add_argument("--init", type=Path, default=DEFAULT_WEIGHTS)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--steps", type=int, default=1100, help="the schedule's length (lr decays over its last 40 %%)")
    ap.add_argument("--lr", type=float, default=2e-4)
    ap.add_argument("--gan", action=argparse.BooleanOptionalAction, default=False)
    ap.add_argument("--figure-mse-weight", type=float, default=20.0)
    ap.add_argument("--figure-ssim-weight", type=float, default=0.0)
    ap.add_argument("--part-weight", type=float, default=2.0)
    ap.add_argument("--face-window", type=float, default=0.0, help="EDN's face enhancer on this share of the side")
    ap.add_argument("--face-weight", type=float, default=10.0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0, help="training seed (data order, views, initial weights)")
    ap.add_argument(
        "--exemplars",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="condition on the nearest bank frame warped onto the pose (renderer.exemplar)",
    )
    ap.add_argument("--exemplar-count", type=int, default=64)
    ap.add_argument(
        "--exemplar-window",
        type=float,
        default=1.0,
        help="seconds: a training frame's exemplar is never this close to it",
    )
    ap.add_argument("--augment", type=float, default=0.0, help="random view strength (0: off)")
    ap.add_argument("--ngf", type=int, default=0, help="scratch: global network width (0: the shipped one's)")
    ap.add_argument("--ngf-local", type=int, default=0, help="scratch: local enhancer width (0: the shipped one's)")
    ap.add_argument(
        "--warp-alone",
        action="store_true",
        help="also score the trained run's exemplar bank alone: the nearest frame warped, no network",
    )
    ap.add_argument(
        "--ceiling",
        action="store_true",
        help="also print what the figures can reach: the real person over the plate, the crop round trip",
    )
    args = ap.parse_args(argv)
    args.minutes = [float(m) for m in args.minutes.split(",")]
    torch.set_num_threads(args.threads)
    args.work.mkdir(parents=True, exist_ok=True)
    folder = args.work / "dancer"
    if not (folder / "meta.json").exists():
        from train.data.prepare import prepare_dancer

        meta = prepare_dancer(args.video, folder, progress=False)
        print(
            f"prepared: {meta['frames_kept']} of {meta['frames_total']} frames kept "
            f"({meta['frames_kept'] / meta['frames_total']:.1%}); {meta['seconds']['total']} s",
            flush=True,
        )
    judge = Judge(folder, args.video)
    print(
        f"held out: frames {judge.first_val}..{judge.val[-1]} ({len(judge.val)}); judged at "
        f"{judge.plate.shape[1]}x{judge.plate.shape[0]}",
        flush=True,
    )
    header = "| start | CPU min | steps | " + " | ".join(METRICS) + " |"
    print(header + "\n|" + "---|" * (3 + len(METRICS)), flush=True)
    base = [
        reference_row(judge, "plate baseline", judge.to_source(np.repeat(judge.plate[None], len(judge.val), 0))),
        reference_row(judge, "nearest pose baseline", judge.near),
    ]
    if args.ceiling:
        base += ceiling_rows(judge)
    for r in base:
        print(_row(r), flush=True)
    rows = list(base)
    for start in [s for s in args.start.split(",") if s.strip() != "none"]:
        got = run_start(args, start.strip(), folder, judge)
        rows += got
        strip(
            judge,
            np.load(args.work / f"pred_{start.strip()}_{args.minutes[-1]:g}.npy"),
            args.work / f"strip_{start.strip()}.png",
        )
    (args.work / "results.json").write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
