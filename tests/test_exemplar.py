"""Exemplar warping (renderer.exemplar, issue 16): a stored frame of the dancer, cut into body
parts and moved bone by bone onto a new pose, must bring the dancer's own picture to that
pose; the bank travels inside the weights file, and a damaged bank is refused by name."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from generator.contract.errors import InputError
from renderer.exemplar import EXEMPLAR_CHANNELS, PARTS, ExemplarBank, part_map

SIZE = 96


def _drawn(seed: int, frames: int, size: int = SIZE):
    """A drawn dancer ('ava': striped shirt, jeans) dancing: poses, frames, masks."""
    from test_real_dancer import _drawn_dance
    from train.data.synthetic.dancer import draw_dancer

    seq = _drawn_dance("ava", seed, frames, size)
    drawn = [
        draw_dancer(seq.keypoints[t], seq.confidence[t], "ava", (size, size), return_mask=True) for t in range(frames)
    ]
    return seq, np.stack([d[0] for d in drawn]), np.stack([d[1] > 127 for d in drawn])


def _psnr(a: np.ndarray, b: np.ndarray, where: np.ndarray) -> float:
    mse = ((a.astype(np.float64) - b) ** 2)[where].mean()
    return float(10 * np.log10(255**2 / max(mse, 1e-10)))


def _composite(warp: np.ndarray, room: np.ndarray) -> np.ndarray:
    rgb, cover = (warp[:3].transpose(1, 2, 0) + 1) * 127.5, (warp[3] + 1) / 2
    return (rgb + room * (1 - cover[..., None])).clip(0, 255)


def test_every_mask_pixel_goes_to_the_part_with_the_nearest_bone():
    seq, frames, masks = _drawn(1003, 1)
    parts = part_map(masks[0], seq.keypoints[0], seq.confidence[0])
    assert ((parts > 0) == masks[0]).all()  # all of the dancer, nothing else
    names = [p.name for p in PARTS]
    from generator.contract.skeleton import J

    for joint, part in (("nose", "head"), ("r_knee", "r_thigh"), ("l_ankle", "l_shin")):
        x, y = np.round(seq.keypoints[0, J[joint]]).astype(int)
        window = parts[y - 1 : y + 2, x - 1 : x + 2]
        assert names.index(part) + 1 in window, (joint, np.unique(window))


def test_a_frame_warped_onto_its_own_pose_is_itself():
    seq, frames, masks = _drawn(1003, 1)
    bank = ExemplarBank.choose(frames, masks, seq.keypoints, seq.confidence, 1)
    warp = bank.warp(seq.keypoints[0], seq.confidence[0])
    assert warp.shape == (EXEMPLAR_CHANNELS, SIZE, SIZE) and warp.min() >= -1 and warp.max() <= 1
    from scipy.ndimage import binary_erosion

    inside = binary_erosion(masks[0], iterations=2)
    assert ((warp[3] + 1) / 2)[inside].min() > 0.95
    assert _psnr(_composite(warp, np.zeros_like(frames[0])), frames[0], inside) > 35


def test_the_warp_brings_the_dancer_to_a_new_pose():
    """An exemplar in another pose, bent onto the target pose, matches the target's real
    picture far better than the exemplar as it is (what the nearest-frame baseline pastes)."""
    from train.data.synthetic.appearance import background, get_appearance

    seq, frames, masks = _drawn(1004, 40)
    room = background(get_appearance("ava"), (SIZE, SIZE)).astype(np.float64)
    gains = []
    for src, dst in ((0, 20), (5, 35), (12, 30)):
        bank = ExemplarBank.choose(frames[[src]], masks[[src]], seq.keypoints[[src]], seq.confidence[[src]], 1)
        warped = _composite(bank.warp(seq.keypoints[dst], seq.confidence[dst]), room)
        figure = masks[dst] | masks[src]
        gains.append(_psnr(warped, frames[dst], figure) - _psnr(frames[src], frames[dst], figure))
    print("warp gain over the pasted exemplar (dB):", np.round(gains, 2))
    assert min(gains) > 2.0, gains


def test_the_bank_spreads_over_poses_and_never_lends_a_frame_its_own_neighbours():
    from renderer.exemplar import _pose_distance, pose_descriptor

    seq, frames, masks = _drawn(1005, 30)
    bank = ExemplarBank.choose(frames, masks, seq.keypoints, seq.confidence, 6)
    assert len(set(bank.frames.tolist())) == len(bank.frames) == 6
    # Farthest-point sampling: the pose farthest from the bank is nearer to it than the one
    # farthest from six frames taken evenly through the clip, or six at random.
    desc, seen = pose_descriptor(seq.keypoints, seq.confidence)

    def reach(chosen):
        return max(min(_pose_distance(desc[chosen], seen[chosen], desc[t], seen[t])) for t in range(30))

    rng = np.random.default_rng(0)
    random = np.mean([reach(rng.choice(30, 6, replace=False)) for _ in range(20)])
    assert reach(bank.frames) <= reach(np.linspace(0, 29, 6).astype(int))
    assert reach(bank.frames) < 0.8 * random, (reach(bank.frames), random)
    t = int(bank.frames[2])
    assert bank.frames[bank.nearest(seq.keypoints[t], seq.confidence[t])] == t
    picked = bank.frames[bank.nearest(seq.keypoints[t], seq.confidence[t], exclude=t, window=3)]
    assert abs(int(picked) - t) > 3


def _train_tiny(folder: Path, run: Path, exemplars: bool, steps: int = 2) -> Path:
    from renderer.networks import RendererNetConfig
    from train.renderer_training.losses import LossConfig
    from train.renderer_training import RendererTrainConfig, train
    from train.renderer_training.surgery import NetChanges

    cfg = RendererTrainConfig(
        size=SIZE // 2,
        steps=steps,
        lr=2e-3,
        val_fraction=0.2,
        exemplar_count=4,
        net=RendererNetConfig(ngf=8, n_downsample=2, n_blocks=1, outer_kernel=3, composite=True),
        changes=NetChanges(label_mode="fields", exemplars=exemplars),
        losses=LossConfig(gan=False),
        save_every=10**6,
        sample_every=10**6,
        val_every=10**6,
    )
    return train(folder, run, cfg, progress=False)


@pytest.fixture
def drawn_folder(tmp_path):
    from test_real_dancer import _drawn_folder

    return _drawn_folder(tmp_path / "ava", "ava", 1006, 16, SIZE // 2)


def test_the_bank_ships_inside_the_weights_and_renders(drawn_folder, tmp_path):
    from renderer.render import Renderer

    torch.set_num_threads(1)
    weights = _train_tiny(drawn_folder, tmp_path / "run", exemplars=True)
    r = Renderer.from_pretrained(weights, device="cpu", precision="fp32")
    assert r.config.net.exemplar_channels == EXEMPLAR_CHANNELS and len(r.bank.frames) == 4
    assert r.bank.frames.max() < 13  # chosen from the training frames only
    from generator.contract.poses import PoseSequence

    poses = PoseSequence.load(drawn_folder / "poses.npz")
    frames = list(r.render(poses))
    assert len(frames) == len(poses) and frames[0].shape == (SIZE // 2, SIZE // 2, 3)
    # Several streams share the bank (its cut-out cache is locked): the same frames, in order.
    many = poses.replace(
        keypoints=np.concatenate([poses.keypoints] * 8), confidence=np.concatenate([poses.confidence] * 8)
    )
    assert len(list(r.render(many, streams=3))) == len(many)
    # Shipped as fp16, the bank keeps its pictures and parts exactly, its poses to a pixel.
    from generator.contract.weights import load_weights, save_weights
    from renderer.render import KIND

    tensors, config, extra = load_weights(weights, KIND)
    save_weights(tmp_path / "fp16.safetensors", tensors, KIND, config, extra=extra, dtype=torch.float16)
    half = Renderer.from_pretrained(tmp_path / "fp16.safetensors", device="cpu", precision="fp32").bank
    assert np.array_equal(half.images, r.bank.images) and np.array_equal(half.parts, r.bank.parts)
    assert np.abs(half.keypoints - r.bank.keypoints).max() < 0.1
    # The exemplar channels reach the network: other bank pictures, other frames.
    r.bank.images[:] = 255 - r.bank.images
    r.bank._layers.clear()
    assert not np.array_equal(list(r.render(poses))[3], frames[3])


def test_a_damaged_bank_is_refused_naming_the_file(drawn_folder, tmp_path):
    from safetensors.torch import load_file, save_file
    from renderer.render import Renderer

    torch.set_num_threads(1)
    weights = _train_tiny(drawn_folder, tmp_path / "run", exemplars=True)
    from safetensors import safe_open

    with safe_open(str(weights), "pt") as f:
        meta = f.metadata()
    tensors = load_file(str(weights))
    cases = {
        "missing": {k: v for k, v in tensors.items() if k != "exemplar.parts"},
        "shape": {**tensors, "exemplar.images": tensors["exemplar.images"][:, :5].contiguous()},
        "dtype": {**tensors, "exemplar.parts": tensors["exemplar.parts"].float()},
    }
    for name, bad in cases.items():
        path = tmp_path / f"{name}.safetensors"
        save_file(bad, str(path), metadata=meta)
        with pytest.raises(InputError, match=f"{name}.safetensors"):
            Renderer.from_pretrained(path, device="cpu")
    # A bank beside a network that takes no exemplar channels is not this renderer's.
    plain = _train_tiny(drawn_folder, tmp_path / "plain", exemplars=False)
    own = load_file(str(plain))
    with safe_open(str(plain), "pt") as f:
        plain_meta = f.metadata()
    save_file(
        {**own, **{k: v for k, v in tensors.items() if k.startswith("exemplar.")}},
        str(tmp_path / "foreign.safetensors"),
        metadata=plain_meta,
    )
    with pytest.raises(InputError, match="foreign.safetensors.*exemplar"):
        Renderer.from_pretrained(tmp_path / "foreign.safetensors", device="cpu")
    from renderer.app.cli import main

    assert (
        main(
            [
                "render",
                str(drawn_folder / "poses.npz"),
                "--dancer",
                str(tmp_path / "shape.safetensors"),
                "-o",
                str(tmp_path / "out.mp4"),
            ]
        )
        == 2
    )
    assert not (tmp_path / "out.mp4").exists()


def test_the_dancer_is_drawn_over_the_warped_exemplar_laid_on_the_room():
    """With alpha 0 a composite renderer shows the exemplar where it covers, the room elsewhere."""
    from renderer.labelmap import label_channels
    from renderer.networks import RendererNetConfig, build_net

    lc = label_channels("fields")
    cfg = RendererNetConfig(
        ngf=4,
        n_downsample=1,
        n_blocks=1,
        outer_kernel=3,
        label_channels=lc + EXEMPLAR_CHANNELS,
        exemplar_channels=EXEMPLAR_CHANNELS,
        composite=True,
        background_size=8,
    )
    g = build_net(cfg)
    with torch.no_grad():
        g.background.fill_(-0.5)
    x = torch.zeros(1, cfg.input_channels, 8, 8)
    x[:, lc : lc + 3] = -1  # nothing warped ...
    x[:, lc + 3] = -1
    x[:, lc : lc + 3, :4] = 0.6  # ... but the top half: colour 0.8, premultiplied
    x[:, lc + 3, :4] = 1.0
    under = g.under(x)
    torch.testing.assert_close(under[:, :, :4], torch.full((1, 3, 4, 8), 0.6))
    torch.testing.assert_close(under[:, :, 4:], torch.full((1, 3, 4, 8), -0.5))
    out = torch.zeros(1, 4, 8, 8)
    out[:, 3] = -1  # alpha 0: nothing drawn
    torch.testing.assert_close(g.blend(out, under), under)


def test_a_preset_trains_from_scratch_and_refuses_other_architecture_flags(drawn_folder, tmp_path, capsys):
    from train.cli import main
    from train.renderer_training import preset

    net, changes = preset("quality")
    assert (net.ngf, net.ngf_local, changes.exemplars, changes.label_mode) == (24, 16, True, "fields")
    for extra in (["--init", str(tmp_path / "w.safetensors")], ["--input-rank", "4"], ["--no-exemplars"]):
        assert (
            main(["renderer", "--data", str(drawn_folder), "-o", str(tmp_path / "run"), "--preset", "quality", *extra])
            == 2
        )
        assert "--preset" in capsys.readouterr().err
        assert not (tmp_path / "run").exists()
    # the face enhancer and the figure SSIM term (a recipe's setting) go with a preset
    recipe = tmp_path / "face.toml"
    recipe.write_text('command = "renderer"\n[[stage]]\nfigure_ssim_weight = 20.0\nexemplar_count = 4\n')
    assert (
        main(
            [
                "renderer",
                "--data",
                str(drawn_folder),
                "-o",
                str(tmp_path / "face"),
                "--preset",
                "realtime",
                "--face-window",
                "0.25",
                "--recipe",
                str(recipe),
                "--steps",
                "2",
                "--no-gan",
            ]
        )
        == 0
    )
    config = json.loads((tmp_path / "face" / "config.json").read_text())
    assert config["renderer"]["net"]["face_window"] == 0.25 and config["train"]["losses"]["figure_ssim_weight"] == 20
    with open(tmp_path / "face" / "log.csv") as f:
        row = next(csv.DictReader(f))
    assert float(row["face"]) > 0 and float(row["figure_ssim"]) > 0


def test_a_mirrored_training_view_mirrors_the_exemplar_with_the_dancer(drawn_folder):
    """Under --augment the exemplar is warped onto the frame's own pose and then moved with the
    frame: mirrored, it is the mirror image (not the unmirrored dancer bent onto a mirrored pose)."""
    from train.renderer_training.data import DancerFrames

    s = SIZE // 2
    data = DancerFrames(drawn_folder, s, "fields")
    data.build_bank(4, np.arange(12), 0)
    mirror = np.array([[-1.0, 0, s - 1], [0, 1, 0]])
    idx = np.array([13, 14])
    plain, seen = data.labels(idx), data.labels(idx, np.stack([mirror, mirror]))
    ex = slice(-EXEMPLAR_CHANNELS, None)
    np.testing.assert_allclose(seen[:, ex], plain[:, ex, :, ::-1], atol=1e-5)
    assert not np.allclose(seen[:, :3], plain[:, :3])  # the stick figure is redrawn
    assert not np.allclose(seen[:, ex], plain[:, ex], atol=1e-2)


def test_the_exclusion_window_shrinks_with_a_short_clip():
    from train.renderer_training.trainer import exemplar_window

    assert exemplar_window(1.0, 24.0, 2000) == 24  # a long clip: the seconds asked for
    assert exemplar_window(1.0, 30.0, 65) == 3  # 2.6 s: 5 % of its frames
    assert exemplar_window(0.0, 30.0, 400) == 0
