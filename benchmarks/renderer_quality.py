"""Renderer quality against drawn ground truth, and the drawn dancer folders it trains on.

    python benchmarks/renderer_quality.py make-dancer --out DIR --appearance ava --songs 5 --seconds 10
    python benchmarks/renderer_quality.py evaluate --weights W.safetensors --appearance ava [--strip S.png]

``make-dancer`` writes a dancer folder (frames/, masks/, poses.npz, background.png, meta.json)
of the synthetic world's choreographed dances drawn by ``train.data.synthetic.dancer.draw_dancer``.
``evaluate`` renders dances the model never saw (other seeds) and compares each frame with
draw_dancer's picture of the same pose: full-frame SSIM and PSNR, PSNR on the figure's pixels
(ground-truth mask dilated 5 px) and, pooled over frames, on its outline, shirt pattern and the
rest of its inside, body-crop SSIM; on a slow dance, the mean frame-to-frame
change of the static background (smoothing on and off) against the ground truth's.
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

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from generator.contract.poses import PoseSequence  # noqa: E402
from renderer.render import Renderer  # noqa: E402
from train.data.synthetic.appearance import background, get_appearance  # noqa: E402
from train.data.synthetic.choreography import choreograph  # noqa: E402
from train.data.synthetic.dancer import draw_dancer  # noqa: E402
from train.data.synthetic.music import make_song  # noqa: E402

STYLES = ("popping", "locking", "anime")


def dances(appearance: str, n_songs: int, seconds: float, seed: int, size: int) -> list[PoseSequence]:
    body = get_appearance(appearance).body()
    out = []
    for i in range(n_songs):
        song = make_song(seed + i, seconds)
        from generator.music import music_features

        feats = music_features(song.music())
        out.append(choreograph(feats, STYLES[(seed + i) % 3], seed=seed + i, size=(size, size), body=body))
    return out


def make_dancer(out: Path, appearance: str, n_songs: int, seconds: float, seed: int, size: int) -> None:
    seqs = dances(appearance, n_songs, seconds, seed, size)
    (out / "frames").mkdir(parents=True, exist_ok=True)
    (out / "masks").mkdir(exist_ok=True)
    t = 0
    starts = []
    for seq in seqs:
        starts.append(t)
        for k in range(len(seq)):
            img, mask = draw_dancer(seq.keypoints[k], seq.confidence[k], appearance, (size, size), return_mask=True)
            cv2.imwrite(str(out / "frames" / f"{t:06d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            cv2.imwrite(str(out / "masks" / f"{t:06d}.png"), mask)
            t += 1
    kp = np.concatenate([s.keypoints for s in seqs])
    cf = np.concatenate([s.confidence for s in seqs])
    PoseSequence(kp, cf, 30.0, (size, size), None, {"appearance": appearance}).save(out / "poses.npz")
    cv2.imwrite(
        str(out / "background.png"),
        cv2.cvtColor(background(get_appearance(appearance), (size, size)), cv2.COLOR_RGB2BGR),
    )
    (out / "meta.json").write_text(
        json.dumps(
            {
                "source": f"draw_dancer({appearance}), {n_songs} choreographed songs of {seconds}s, seed {seed}",
                "fps": 30,
                "size": [size, size],
                "crop_box": [0, 0, size, size],
                "appearance": appearance,
                "clip_starts": starts,
            }
        )
    )
    print(f"{out}: {t} frames")


# --- metrics ----------------------------------------------------------------------------------


def ssim_map(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """SSIM map (Gaussian window 11, sigma 1.5) on [0, 255] RGB, averaged over channels."""
    a, b = a.astype(np.float64), b.astype(np.float64)
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    blur = lambda x: cv2.GaussianBlur(x, (11, 11), 1.5)  # noqa: E731
    ma, mb = blur(a), blur(b)
    va, vb, cov = blur(a * a) - ma**2, blur(b * b) - mb**2, blur(a * b) - ma * mb
    s = ((2 * ma * mb + c1) * (2 * cov + c2)) / ((ma**2 + mb**2 + c1) * (va + vb + c2))
    return s.mean(-1)


def psnr(a: np.ndarray, b: np.ndarray, where: np.ndarray | None = None) -> float:
    d = (a.astype(np.float64) - b.astype(np.float64)) ** 2
    mse = d.mean() if where is None else d[where].mean()
    return float(10 * np.log10(255**2 / max(mse, 1e-10)))


def figure_regions(truth: np.ndarray, mask: np.ndarray, plain: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Where the figure error can sit: the figure (mask dilated 5 px), its outline (a 5 px band
    across the mask's edge), the shirt pattern (where ``plain``, the same pose drawn without a
    pattern, differs; off the outline) and the rest of the inside."""
    m = (mask > 0).astype(np.uint8)
    fig = cv2.dilate(m, np.ones((11, 11), np.uint8)) > 0
    outline = (cv2.dilate(m, np.ones((5, 5), np.uint8)) - cv2.erode(m, np.ones((5, 5), np.uint8))) > 0
    out = {"figure": fig, "outline": outline & fig}
    pattern = np.zeros_like(fig)
    if plain is not None:
        diff = (np.abs(truth.astype(np.int16) - plain).sum(-1) > 0).astype(np.uint8)
        pattern = (cv2.dilate(diff, np.ones((3, 3), np.uint8)) > 0) & ~outline & fig
        out["pattern"] = pattern
    out["inside"] = fig & ~outline & ~pattern
    return out


def frame_metrics(gen: np.ndarray, truth: np.ndarray, mask: np.ndarray, plain: np.ndarray | None = None) -> dict:
    """Full-frame SSIM / PSNR, PSNR over each figure region (the squared error summed, so the
    per-region values pool over frames as ``sse``/``n``), body-crop SSIM."""
    regions = figure_regions(truth, mask, plain)
    fig = regions["figure"]
    smap = ssim_map(gen, truth)
    ys, xs = np.nonzero(fig)
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    sq = ((gen.astype(np.float64) - truth) ** 2).mean(-1)
    out = {
        "ssim": float(smap.mean()),
        "psnr": psnr(gen, truth),
        "figure_psnr": psnr(gen, truth, fig),
        "body_ssim": float(ssim_map(gen[y0:y1, x0:x1], truth[y0:y1, x0:x1]).mean()),
    }
    for name, where in regions.items():
        out[f"sse_{name}"], out[f"n_{name}"] = float(sq[where].sum()), float(where.sum())
    return out


def pooled_psnr(rows: list[dict], region: str) -> float:
    """PSNR of one figure region over all frames (pooled squared error)."""
    mse = sum(r[f"sse_{region}"] for r in rows) / max(1.0, sum(r[f"n_{region}"] for r in rows))
    return float(10 * np.log10(255**2 / max(mse, 1e-10)))


def background_change(frames: list[np.ndarray], masks: list[np.ndarray]) -> float:
    """Mean |frame t - frame t-1| (in 0..1 units) over pixels far from the figure in both frames."""
    vals = []
    for t in range(1, len(frames)):
        away = cv2.dilate(((masks[t] > 0) | (masks[t - 1] > 0)).astype(np.uint8), np.ones((25, 25), np.uint8)) == 0
        d = np.abs(frames[t].astype(np.float64) - frames[t - 1].astype(np.float64)).mean(-1)
        vals.append(d[away].mean() / 255)
    return float(np.mean(vals))


def evaluate(
    weights: str | None,
    appearance: str,
    seed: int,
    n_songs: int,
    seconds: float,
    strip: Path | None,
    precision: str = "fp32",
) -> dict:
    r = Renderer.from_pretrained(weights, device="cpu", precision=precision)
    size = r.size
    look = get_appearance(appearance)
    plain = replace(look, pattern="plain") if look.pattern != "plain" else None
    rows = []
    strip_cols = []
    t0, n_frames = time.perf_counter(), 0
    for i, seq in enumerate(dances(appearance, n_songs, seconds, seed, size)):
        for t, gen in enumerate(r.render(seq)):
            truth, mask = draw_dancer(seq.keypoints[t], seq.confidence[t], appearance, (size, size), return_mask=True)
            untextured = (
                None if plain is None else draw_dancer(seq.keypoints[t], seq.confidence[t], plain, (size, size))
            )
            rows.append(frame_metrics(gen, truth, mask, untextured))
            n_frames += 1
            if strip is not None and i == 0 and t % 45 == 20 and len(strip_cols) < 6:
                strip_cols.append(np.concatenate([gen, truth], 0))
    result = {k: float(np.mean([r_[k] for r_ in rows])) for k in rows[0] if not k.startswith(("sse_", "n_"))}
    for region in ("outline", "pattern", "inside"):  # where the figure's error sits
        if f"sse_{region}" in rows[0]:
            result[f"{region}_psnr"] = pooled_psnr(rows, region)
    result["frames"] = n_frames
    # Temporal: a slow dance (the same choreography played at a third of the speed).
    slow = dances(appearance, 1, seconds, seed + 100, size)[0]
    slow = slow.resample(slow.fps * 3).replace(fps=slow.fps).slice(0, 150)
    truth_frames, masks = [], []
    for t in range(len(slow)):
        img, m = draw_dancer(slow.keypoints[t], slow.confidence[t], appearance, (size, size), return_mask=True)
        truth_frames.append(img)
        masks.append(m)
    result["bg_change_truth"] = background_change(truth_frames, masks)
    result["bg_change_smoothing_on"] = background_change(list(r.render(slow)), masks)
    result["bg_change_smoothing_off"] = background_change(list(r.render(slow, smoothing=False)), masks)
    if strip is not None and strip_cols:
        cv2.imwrite(str(strip), cv2.cvtColor(np.concatenate(strip_cols, 1), cv2.COLOR_RGB2BGR))
    result["seconds"] = round(time.perf_counter() - t0, 1)
    return result


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    m = sub.add_parser("make-dancer")
    m.add_argument("--out", required=True, type=Path)
    e = sub.add_parser("evaluate")
    e.add_argument("--weights", help="renderer weights (default: the shipped dancer)")
    e.add_argument("--strip", type=Path, help="write a PNG strip: generated (top) over ground truth")
    e.add_argument("--precision", default="fp32")
    e.add_argument("--threads", type=int, default=1)
    e.add_argument("--json", type=Path, help="also write the numbers here")
    for q in (m, e):
        q.add_argument("--appearance", default="ava")
        q.add_argument("--songs", type=int, default=2)
        q.add_argument("--seconds", type=float, default=10.0)
        q.add_argument("--size", type=int, default=256)
    m.add_argument("--seed", type=int, default=0)
    e.add_argument("--seed", type=int, default=1000, help="dances the training folders never used")
    args = p.parse_args(argv)
    if args.cmd == "make-dancer":
        make_dancer(args.out, args.appearance, args.songs, args.seconds, args.seed, args.size)
        return 0
    import torch

    torch.set_num_threads(args.threads)
    res = evaluate(args.weights, args.appearance, args.seed, args.songs, args.seconds, args.strip, args.precision)
    print("| metric | value |\n|---|---|")
    for k, v in res.items():
        if k.startswith("bg_change"):  # shown in 1/255 units, the goal's unit
            print(f"| {k} (x 1/255) | {v * 255:.4f} |")
        else:
            print(f"| {k} | {v:.4f} |" if isinstance(v, float) else f"| {k} | {v} |")
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
