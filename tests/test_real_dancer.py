"""Tests that guard the picture (issue 16): the shipped dancer keeps its figure quality on a few
frames of the drawn-dancer quality check; a small fine-tune on a new dancer must raise a
held-out figure metric; a moving crop trains against each frame's own view of the room."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from generator.contract.poses import PoseSequence
from renderer.networks import RendererNetConfig

WEIGHTS = Path(__file__).resolve().parents[1] / "renderer" / "weights" / "default.safetensors"
STYLES = ("popping", "locking", "anime")


def _figure_psnr(frames, truths, masks) -> float:
    """PSNR over the figure's pixels (ground-truth mask dilated 5 px), the mean over frames."""
    out = []
    for gen, truth, mask in zip(frames, truths, masks):
        fig = cv2.dilate((mask > 0).astype(np.uint8), np.ones((11, 11), np.uint8)) > 0
        mse = ((gen.astype(np.float64) - truth) ** 2)[fig].mean()
        out.append(10 * np.log10(255**2 / max(mse, 1e-10)))
    return float(np.mean(out))


def _beats(frames: int) -> np.ndarray:
    """Music features of a plain 120 BPM beat (what the choreographer reads: beat flags, onset
    strength, loudness), so no song needs decoding and analysing here."""
    feats = np.zeros((frames, 36), np.float32)
    beat = np.arange(frames) % 15 == 0
    feats[:, 35] = beat
    feats[:, 34] = np.where(beat, 1.0, 0.1)
    feats[:, 33] = 0.5
    return feats


def _drawn_dance(appearance: str, seed: int, frames: int, size: int) -> PoseSequence:
    """A dance of the synthetic world the shipped dancer never saw (as benchmarks/renderer_quality)."""
    from train.data.synthetic.appearance import get_appearance
    from train.data.synthetic.choreography import choreograph

    seq = choreograph(
        _beats(frames), STYLES[seed % 3], seed=seed, size=(size, size), body=get_appearance(appearance).body()
    )
    return seq.slice(0, frames)


def test_shipped_dancer_keeps_its_figure_psnr():
    """27.3 dB measured on these frames (26.4 over the full quality check); the round-2 'fast'
    dancer, visibly blurrier, gets 19.9 here: a blob near the skeleton does not pass."""
    from renderer.render import Renderer
    from train.data.synthetic.dancer import draw_dancer

    torch.set_num_threads(1)
    r = Renderer.from_pretrained(WEIGHTS, device="cpu", precision="fp32")
    scores = []
    for seed in (1002,):
        seq = _drawn_dance("ava", seed, 24, r.size)
        frames = list(r.render(seq))
        drawn = [
            draw_dancer(seq.keypoints[t], seq.confidence[t], "ava", (r.size,) * 2, return_mask=True)
            for t in range(len(seq))
        ]
        scores.append(_figure_psnr(frames, [d[0] for d in drawn], [d[1] for d in drawn]))
    assert min(scores) >= 24.0, scores


def _drawn_folder(folder: Path, appearance: str, seed: int, n: int, size: int) -> Path:
    from train.data.synthetic.appearance import background, get_appearance
    from train.data.synthetic.dancer import draw_dancer

    seq = _drawn_dance(appearance, seed, n, size)
    (folder / "frames").mkdir(parents=True)
    (folder / "masks").mkdir()
    for t in range(n):
        img, mask = draw_dancer(seq.keypoints[t], seq.confidence[t], appearance, (size, size), return_mask=True)
        cv2.imwrite(str(folder / "frames" / f"{t:06d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(folder / "masks" / f"{t:06d}.png"), mask)
    seq.save(folder / "poses.npz")
    cv2.imwrite(
        str(folder / "background.png"),
        cv2.cvtColor(background(get_appearance(appearance), (size, size)), cv2.COLOR_RGB2BGR),
    )
    (folder / "meta.json").write_text(json.dumps({"source": "test", "fps": 30, "size": [size, size]}))
    return folder


def _held_out_figure_psnr(weights: Path, folder: Path, val: np.ndarray) -> float:
    from train.renderer_training.data import DancerFrames
    from train.renderer_training.samples import generate_sequence
    from train.renderer_training.surgery import load_init

    gen, rcfg = load_init(weights)
    gen.eval()
    data = DancerFrames(folder, rcfg.size, rcfg.label_mode)
    with torch.no_grad():
        fake = generate_sequence(gen, torch.from_numpy(data.labels(val)), rcfg.net)
    frames = ((fake + 1) * 127.5).clamp(0, 255).round().byte().permute(0, 2, 3, 1).numpy()
    masks = [cv2.imread(str(folder / "masks" / f"{t:06d}.png"), cv2.IMREAD_GRAYSCALE) for t in val]
    return _figure_psnr(frames, data.images[val], masks)


def test_a_small_fine_tune_raises_the_held_out_figure_psnr(tmp_path):
    """A tiny renderer trained on dancer 'ava' is fine-tuned on 'ben' (other clothes, other
    body): on ben's last frames, never trained on, the figure PSNR must rise clearly."""
    from train.renderer_training.losses import LossConfig
    from train.renderer_training import RendererTrainConfig, train

    torch.set_num_threads(1)
    size, n = 40, 32
    tiny = dict(ngf=8, n_downsample=2, n_blocks=1, outer_kernel=3, composite=True)
    ava = _drawn_folder(tmp_path / "ava", "ava", 1000, n, size)
    ben = _drawn_folder(tmp_path / "ben", "ben", 1001, n, size)
    base = train(
        ava,
        tmp_path / "base",
        RendererTrainConfig(
            size=size, steps=30, lr=2e-3, val_fraction=0.0, net=RendererNetConfig(**tiny), losses=LossConfig(gan=False)
        ),
        progress=False,
    )
    val = np.arange(int(n * 0.8), n)
    before = _held_out_figure_psnr(base, ben, val)
    tuned = train(
        ben,
        tmp_path / "tuned",
        RendererTrainConfig(
            size=size,
            steps=40,
            lr=1e-3,
            val_fraction=0.2,
            losses=LossConfig(gan=False, part_weight=2.0),
            save_every=1000,
            sample_every=1000,
            val_every=1000,
        ),
        init=base,
        progress=False,
    )
    after = _held_out_figure_psnr(tuned, ben, val)
    print(f"held-out figure PSNR {before:.2f} -> {after:.2f} dB")
    assert after > before + 3.0, (before, after)  # the new plate alone gives +1.2 (lr 0)


def test_a_moving_crop_trains_against_each_frames_view_of_the_room(tmp_path):
    """DancerFrames of a zooming crop gives every frame the full plate seen through its own
    box, and a composite generator with nothing drawn (alpha 0) returns exactly that view."""
    from conftest import crop_by_hand
    from renderer.networks import build_net, net_input
    from train.renderer_training.data import DancerFrames
    from train.renderer_training.samples import set_plate

    size, n = 32, 6
    from renderer_fixtures import make_dancer_folder

    folder = make_dancer_folder(tmp_path / "d", n=n, size=size)
    rng = np.random.default_rng(0)
    full = cv2.GaussianBlur(rng.integers(0, 255, (90, 160, 3)).astype(np.uint8), (5, 5), 2)
    cv2.imwrite(str(folder / "background_full.png"), cv2.cvtColor(full, cv2.COLOR_RGB2BGR))
    boxes = [[10 + 8 * t, 5, 70 + 8 * t, 65] for t in range(n)]  # the crop pans right
    meta = json.loads((folder / "meta.json").read_text())
    meta.update(crop_mode="zoom", crop_boxes=boxes, background_full="background_full.png", background_full_scale=0.5)
    (folder / "meta.json").write_text(json.dumps(meta))
    data = DancerFrames(folder, size)
    plates = data.plate_batch(np.arange(n))
    # Each frame's view resampled here (not with crop_square, the crop DancerFrames itself runs):
    # box t at half scale is (5 + 4 t, 2.5) - (35 + 4 t, 32.5), 30 px of the plate to 32.
    want = np.stack([crop_by_hand(full, np.asarray(b) * 0.5, size) for b in boxes])
    diff = np.abs(((plates.permute(0, 2, 3, 1).numpy() + 1) * 127.5) - want)
    assert diff.max() < 2.0 and diff.mean() < 0.5  # uint8 rounding and cv2's 1/32-pixel taps
    assert np.abs(want[0].astype(int) - want[-1]).mean() > 10  # the views differ: one plate would not do
    gen = build_net(
        RendererNetConfig(ngf=4, n_downsample=1, n_blocks=1, outer_kernel=3, composite=True, background_size=size)
    )
    with torch.no_grad():
        core = gen.net
        last = [m for m in core.modules() if isinstance(m, torch.nn.Conv2d)][-1]
        last.weight.zero_()
        last.bias.zero_()
        last.bias[-1] = -1e4  # alpha = 0: nothing drawn
        set_plate(gen, plates[2:3])
        out = gen(net_input(torch.from_numpy(data.labels(np.array([2]))), None, gen.cfg))
        set_plate(gen, None)
    torch.testing.assert_close(out, plates[2:3])


def test_frames_go_back_into_the_full_frame_over_the_room(tmp_path):
    """``room=DANCER_DIR``: each dancer-centred frame is pasted at the dancer's usual box over
    the full-frame plate; outside the box the video is the plate, inside it the rendering."""
    from generator.contract.errors import InputError
    from renderer.app.pipeline import Pipeline
    from renderer.render import Renderer
    from renderer_fixtures import dance

    torch.set_num_threads(1)
    folder = tmp_path / "room"
    folder.mkdir()
    rng = np.random.default_rng(1)
    plate = cv2.GaussianBlur(rng.integers(0, 255, (181, 321, 3)).astype(np.uint8), (5, 5), 2)  # odd: trimmed
    cv2.imwrite(str(folder / "background_full.png"), cv2.cvtColor(plate, cv2.COLOR_RGB2BGR))
    box = [200.0, 40.0, 440.0, 280.0]  # source pixels; the plate is at scale 0.5
    (folder / "meta.json").write_text(
        json.dumps({"crop_boxes": [box, box], "background_full": "background_full.png", "background_full_scale": 0.5})
    )
    r = Renderer.from_pretrained(WEIGHTS, device="cpu", precision="fp32")
    pipe = Pipeline(None, r)
    result = pipe.result(None, dance(3, r.size), room=folder)
    frames = list(result.frames())
    assert result.frame_size == (320, 180) and all(f.shape == (180, 320, 3) for f in frames)
    inside = frames[0][25:135, 105:215].astype(int)
    assert np.abs(frames[0][:, :95].astype(int) - plate[:180, :95]).max() == 0  # the room, untouched
    assert np.abs(inside - plate[25:135, 105:215]).mean() > 20  # the rendering
    crop = next(iter(r.render(result.dancer_poses.slice(0, 1))))
    small = cv2.resize(crop, (120, 120), interpolation=cv2.INTER_AREA)[5:115, 5:115]
    assert np.abs(inside - small).mean() < 6  # at its box
    (folder / "meta.json").write_text(json.dumps({"crop_boxes": [box]}))
    with pytest.raises(InputError, match="meta.json"):
        pipe.result(None, dance(3, r.size), room=folder)


def test_a_random_view_moves_the_pose_with_the_picture(tmp_path):
    """Augmented pairs (mirror, zoom, turn, shift): every seen joint of the moved pose still lies
    on the moved dancer, the mirrored sides are swapped, and no view is drawn twice alike."""
    from generator.contract.skeleton import J
    from train.renderer_training.data import DancerFrames, view_pair

    folder = _drawn_folder(tmp_path / "ava", "ava", 1007, 8, 64)
    data = DancerFrames(folder, 64, "rgb", figure_dilate=1)
    ends = np.arange(1, 8)
    views = view_pair(data, ends, np.random.default_rng(3), 1.0)
    on, total, mirrored = 0, 0, 0
    for b in range(len(ends)):
        for f in range(2):
            kp, cf, mask = views["keypoints"][b, f], views["confidence"][b, f], views["masks"][b, f]
            for j in np.nonzero(cf > 0)[0]:
                x, y = np.round(kp[j]).astype(int)
                if 0 <= x < 64 and 0 <= y < 64:
                    total += 1
                    on += bool(mask[max(y - 1, 0) : y + 2, max(x - 1, 0) : x + 2].any())
        # the person's right shoulder is on the image's left (the viewer's) unless mirrored
        src = data.poses.keypoints[ends[b]]
        before = np.sign(src[J["l_shoulder"], 0] - src[J["r_shoulder"], 0])
        after = np.sign(views["keypoints"][b, 1, J["l_shoulder"], 0] - views["keypoints"][b, 1, J["r_shoulder"], 0])
        mirrored += before == after  # sides swapped with the picture: the same side of the image
    assert on / total > 0.97, (on, total)
    assert mirrored == len(ends)
    from train.renderer_training.data import random_view

    rng = np.random.default_rng(3)
    flips = [random_view(rng, 64, 1.0)[1] for _ in ends]  # the same draws: some views mirror
    assert any(flips) and not all(flips)
    assert not np.array_equal(views["images"][0, 1], data.images[ends[0]])
