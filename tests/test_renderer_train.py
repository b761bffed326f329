"""Renderer training: a tiny renderer overfits a few frames; fine-tuning loads and changes weights."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import torch
from renderer_fixtures import dance, make_dancer_folder  # noqa: E402

from generator.contract.errors import InputError
from generator.contract.weights import load_weights
from renderer.networks import RendererNetConfig
from renderer.render import Renderer
from train.cli import main as train_main
from train.renderer_training.losses import LossConfig
from train.renderer_training import RendererTrainConfig, train
from train.renderer_training.surgery import NetChanges, freeze, parameter_groups

pytestmark = pytest.mark.usefixtures("one_thread")


TINY = dict(ngf=8, n_downsample=2, n_blocks=1, outer_kernel=3, max_channels=32)


@pytest.fixture(scope="module")
def dancer(tmp_path_factory):
    return make_dancer_folder(tmp_path_factory.mktemp("dancer") / "d", n=10, size=32)


def _log(run: Path) -> list[dict]:
    with open(run / "log.csv") as f:
        return list(csv.DictReader(f))


def test_tiny_renderer_overfits(dancer, tmp_path):
    cfg = RendererTrainConfig(
        size=32,
        steps=150,
        batch_size=2,
        lr=2e-3,
        log_every=10,
        val_every=150,
        sample_every=150,
        save_every=150,
        val_fraction=0.0,
        net=RendererNetConfig(**TINY),
        losses=LossConfig(gan_start=100),
    )
    path = train(dancer, tmp_path / "run", cfg, progress=False)
    rows = _log(tmp_path / "run")
    first, last = rows[0], rows[-1]
    assert float(last["l1"]) < 0.5 * float(first["l1"])
    assert float(last["train_ssim"]) > max(0.8, float(first["train_ssim"]) + 0.15)
    assert last["gan"] and last["temporal"] and float(last["loss_d"]) > 0  # the GAN terms ran
    assert float(last["figure"]) < 0.5 * float(first["figure"])  # masks/ found: the figure term ran
    assert (tmp_path / "run" / "samples" / "step_000150.png").is_file()
    r = Renderer.from_pretrained(path)
    frames = list(r.render(r.normalize_poses(dance(3, 64))))
    assert len(frames) == 3 and frames[0].shape == (32, 32, 3)


def test_figure_term_weighs_the_dancer_not_the_background():
    from train.renderer_training.losses import reconstruction_loss

    real = torch.zeros(1, 3, 16, 16)
    mask = torch.zeros(1, 1, 16, 16)
    mask[..., 4:8, 4:8] = 1
    on_figure, off_figure = real.clone(), real.clone()
    on_figure[..., 4:8, 4:8] = 0.5  # the same error on 16 pixels, on and off the dancer
    off_figure[..., 10:14, 10:14] = 0.5
    cfg = LossConfig(ssim=False)
    a, b = (
        reconstruction_loss(on_figure, real, cfg, figure=mask),
        reconstruction_loss(off_figure, real, cfg, figure=mask),
    )
    assert a["l1"] == pytest.approx(float(b["l1"]))
    assert float(a["figure"]) == pytest.approx(cfg.figure_weight * 0.5) and float(b["figure"]) == 0
    assert "figure" not in reconstruction_loss(on_figure, real, cfg)  # no masks, no term
    assert "figure" not in reconstruction_loss(on_figure, real, LossConfig(figure=False), figure=mask)
    # The squared-error share weighs one large error more than the same L1 spread thin.
    mse = LossConfig(ssim=False, figure_weight=0.0, figure_mse_weight=100.0)
    spread, peak = real.clone(), real.clone()
    spread[..., 4:8, 4:8] = 0.25
    peak[..., 4, 4:8] = 1.0  # the same L1 on the figure, in 4 of its pixels
    f_spread = float(reconstruction_loss(spread, real, mse, figure=mask)["figure"])
    f_peak = float(reconstruction_loss(peak, real, mse, figure=mask)["figure"])
    assert f_spread == pytest.approx(100 * 0.25**2) and f_peak == pytest.approx(4 * f_spread)


def test_fine_tune_loads_weights_changes_them_and_freezes(dancer, tmp_path):
    base = train(
        dancer,
        tmp_path / "base",
        RendererTrainConfig(
            size=32, steps=5, net=RendererNetConfig(**TINY), val_fraction=0.0, losses=LossConfig(gan=False)
        ),
        progress=False,
    )
    before, _, _ = load_weights(base, "renderer")
    out = tmp_path / "ft"
    rc = train_main(
        [
            "renderer",
            "--data",
            str(dancer),
            "-o",
            str(out),
            "--init",
            str(base),
            "--steps",
            "5",
            "--size",
            "32",
            "--freeze",
            "encoder",
            "--no-gan",
            "--export-fp16",
            str(tmp_path / "h.safetensors"),
        ]
    )
    assert rc == 0
    after, config, extra = load_weights(out / "renderer.safetensors", "renderer")
    assert config["net"]["ngf"] == TINY["ngf"]  # architecture came from --init
    groups = parameter_groups(Renderer.from_pretrained(base).net)
    for name in groups["encoder"]:
        torch.testing.assert_close(after[name], before[name])  # frozen
    changed = [n for n in groups["decoder"] if not torch.equal(after[n], before[n])]
    assert changed
    assert extra["training"]["init"] == base.name  # a file name: no absolute path ships (#17)
    half, _, _ = load_weights(tmp_path / "h.safetensors", "renderer", dtype=torch.float16)
    assert all(t.dtype == torch.float16 for t in half.values())


def test_resume_continues_the_run(dancer, tmp_path):
    cfg = lambda steps: RendererTrainConfig(
        size=32,
        steps=steps,
        net=RendererNetConfig(**TINY),
        val_fraction=0.0,  # noqa
        save_every=3,
        log_every=1,
        losses=LossConfig(gan=False),
    )
    train(dancer, tmp_path / "run", cfg(3), progress=False)
    train(dancer, tmp_path / "run", cfg(6), resume=True, progress=False)
    steps = [int(r["step"]) for r in _log(tmp_path / "run")]
    assert steps == [1, 2, 3, 4, 5, 6]


def test_bad_inputs_are_clear_errors(dancer, tmp_path, capsys):
    assert train_main(["renderer", "--data", str(tmp_path / "nope"), "-o", str(tmp_path / "r")]) == 2
    assert "dancer folder not found" in capsys.readouterr().err
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\0" * 100)
    assert train_main(["renderer", "--data", str(dancer), "-o", str(tmp_path / "r"), "--init", str(bad)]) == 2
    assert "bad.safetensors" in capsys.readouterr().err
    g = Renderer.from_pretrained(
        train(
            dancer,
            tmp_path / "b",
            RendererTrainConfig(size=32, steps=1, net=RendererNetConfig(**TINY), losses=LossConfig(gan=False)),
            progress=False,
        )
    ).net
    with pytest.raises(InputError, match="matches no generator parameter"):
        freeze(g, ("no_such_layer",))
    assert np.isfinite(sum(p.sum().item() for p in g.parameters()))


def test_grow_a_local_enhancer_from_a_half_size_global(dancer, tmp_path):
    small = train(
        dancer,
        tmp_path / "g",
        RendererTrainConfig(
            size=16, steps=2, net=RendererNetConfig(**TINY), val_fraction=0.0, losses=LossConfig(gan=False)
        ),
        progress=False,
    )
    before, _, _ = load_weights(small, "renderer")
    big = train(
        dancer,
        tmp_path / "le",
        RendererTrainConfig(size=32, steps=2, val_fraction=0.0, changes=NetChanges(grow=True)),
        init=small,
        progress=False,
    )
    after, config, _ = load_weights(big, "renderer")
    assert config["net"]["local_enhancer"] and config["size"] == 32
    assert set(f"global_net.{k}" for k in before) <= set(after)
    frames = list(Renderer.from_pretrained(big).render(dance(2, 32)))
    assert frames[0].shape == (32, 32, 3)


def test_carry_over_to_fields_and_composite_keeps_what_the_network_did(dancer, tmp_path):
    from renderer.labelmap import label_map
    from renderer.networks import net_input
    from train.renderer_training.surgery import ALPHA_BIAS, NetChanges, load_init

    base = train(
        dancer,
        tmp_path / "base",
        RendererTrainConfig(
            size=32, steps=3, net=RendererNetConfig(**TINY), val_fraction=0.0, losses=LossConfig(gan=False)
        ),
        progress=False,
    )
    old = Renderer.from_pretrained(base).net
    seq = dance(2, 32)
    rgb = torch.from_numpy(label_map(seq.keypoints[0], seq.confidence[0], (32, 32), "rgb"))[None]
    fields = torch.from_numpy(label_map(seq.keypoints[0], seq.confidence[0], (32, 32), "fields"))[None]
    wide, cfg = load_init(base, NetChanges(label_mode="fields"))
    with torch.no_grad():
        want = old(net_input(rgb, None, old.cfg))
        torch.testing.assert_close(wide.eval()(net_input(fields, None, cfg.net)), want)
        comp, ccfg = load_init(base, NetChanges(label_mode="fields", composite=True))
        comp.background.uniform_(-1, 1)
        alpha = 0.5 * (np.tanh(ALPHA_BIAS) + 1)
        torch.testing.assert_close(
            comp.eval()(net_input(fields, None, ccfg.net)), alpha * want + (1 - alpha) * comp.background
        )
    # The command line: fine-tune the rgb model into a composite fields model; the plate starts
    # as the folder's background.png, else as the median frame (right wherever the dancer moves).
    import shutil
    import cv2
    from renderer_fixtures import background

    with_plate = tmp_path / "with_plate"
    shutil.copytree(dancer, with_plate)
    cv2.imwrite(str(with_plate / "background.png"), cv2.cvtColor(background(32), cv2.COLOR_RGB2BGR))
    for folder, steps in ((with_plate, "1"), (dancer, "2")):
        out = tmp_path / f"ft_{folder.name}"
        assert (
            train_main(
                [
                    "renderer",
                    "--data",
                    str(folder),
                    "-o",
                    str(out),
                    "--init",
                    str(base),
                    "--steps",
                    steps,
                    "--size",
                    "32",
                    "--label-mode",
                    "fields",
                    "--composite",
                    "--no-gan",
                    "--lr",
                    "1e-9",
                ]
            )
            == 0
        )
        r = Renderer.from_pretrained(out / "renderer.safetensors")
        assert r.config.label_mode == "fields" and r.config.net.composite
        err = np.abs(((r.net.background[0].permute(1, 2, 0) + 1) * 127.5).numpy() - background(32)).max(-1)
        if folder == with_plate:
            assert err.max() < 0.6
        else:
            masks = np.stack([cv2.imread(str(m), cv2.IMREAD_GRAYSCALE) for m in sorted((dancer / "masks").glob("*"))])
            assert np.median(err[(masks == 0).all(0)]) < 1 and err.max() > 10  # the figure never left the middle
    assert list(r.render(dance(2, 32)))[0].shape == (32, 32, 3)
    with pytest.raises(InputError, match="can only add"):
        load_init(out / "renderer.safetensors", NetChanges(label_mode="rgb"))
    textured, tcfg = load_init(out / "renderer.safetensors", NetChanges(texture_channels=2))  # + a body texture
    with torch.no_grad():
        x = net_input(fields, None, tcfg.net)
        torch.testing.assert_close(textured.eval()(x), r.net(x))
    with pytest.raises(InputError, match="fields"):
        load_init(base, NetChanges(texture_channels=2))  # rgb labels have no body frame


def test_tiny_composite_textured_fields_renderer_overfits(dancer, tmp_path):
    cfg = RendererTrainConfig(
        size=32,
        steps=120,
        batch_size=2,
        lr=2e-3,
        log_every=10,
        val_every=120,
        sample_every=120,
        save_every=120,
        val_fraction=0.0,
        net=RendererNetConfig(**TINY),
        losses=LossConfig(gan_start=80),
        changes=NetChanges(label_mode="fields", composite=True, texture_channels=2),
    )
    train(dancer, tmp_path / "run", cfg, progress=False)
    rows = _log(tmp_path / "run")
    assert float(rows[-1]["l1"]) < 0.5 * float(rows[0]["l1"])
    assert float(rows[-1]["figure"]) < 0.5 * float(rows[0]["figure"])  # the dancer is learnt, not only the room
    assert float(rows[-1]["train_ssim"]) > 0.93
    texture = load_weights(tmp_path / "run" / "renderer.safetensors", "renderer")[0]["net.texture"]
    assert texture.abs().max() > 1.0  # its own lr (x50): at the net's, 120 Adam steps move it <= 0.24


def test_factorised_input_convs_keep_the_network_where_its_weights_allow(dancer, tmp_path):
    from renderer.networks import count_macs, net_input
    from train.renderer_training.surgery import NetChanges, load_init

    base = train(
        dancer,
        tmp_path / "base",
        RendererTrainConfig(
            size=32, steps=2, net=RendererNetConfig(**TINY), val_fraction=0.0, losses=LossConfig(gan=False)
        ),
        progress=False,
    )
    full, cfg = load_init(base)
    x = net_input(torch.randn(1, 3, 32, 32), torch.randn(1, 3, 32, 32), cfg.net)
    with torch.no_grad():
        low, lcfg = load_init(base, NetChanges(input_rank=5))  # 6 inputs -> rank 5: an approximation
        approx = low.eval()(x)
        first = full.head[0] if hasattr(full, "head") else full.global_net.head[0]
        first.weight[:, 2] = 0  # an input the network ignores: rank 5 is exact
        low2 = type(low)(lcfg.net)
        from train.renderer_training.surgery import factorize_input_convs

        factorize_input_convs(full.eval(), low2)
        torch.testing.assert_close(low2.eval()(x), full(x), atol=1e-5, rtol=1e-4)
    assert lcfg.net.input_rank == 5 and not torch.allclose(approx, full(x))
    assert count_macs(low, x) < count_macs(full, x)
    with pytest.raises(InputError, match="factorised already"):
        out = tmp_path / "low"
        assert (
            train_main(
                [
                    "renderer",
                    "--data",
                    str(dancer),
                    "-o",
                    str(out),
                    "--init",
                    str(base),
                    "--steps",
                    "1",
                    "--size",
                    "32",
                    "--input-rank",
                    "4",
                    "--no-gan",
                ]
            )
            == 0
        )
        load_init(out / "renderer.safetensors", NetChanges(input_rank=3))


def test_a_face_enhancer_learns_the_head_window_and_ships_in_the_weights(dancer, tmp_path):
    cfg = RendererTrainConfig(
        size=32,
        steps=80,
        batch_size=2,
        lr=2e-3,
        log_every=10,
        val_every=80,
        sample_every=80,
        save_every=80,
        val_fraction=0.0,
        net=RendererNetConfig(**TINY),
        losses=LossConfig(gan_start=60),
        changes=NetChanges(label_mode="fields", composite=True, face_window=0.25),
    )
    path = train(dancer, tmp_path / "run", cfg, progress=False)
    rows = _log(tmp_path / "run")
    assert float(rows[-1]["face"]) < 0.5 * float(rows[0]["face"])
    assert rows[-1]["face_gan"] and not rows[0]["face_gan"]  # its discriminator joins with the GANs
    tensors, config, _ = load_weights(path, "renderer")
    assert config["net"]["face_window"] == 0.25
    last = max(
        (k for k in tensors if k.startswith("face.net.") and k.endswith(".weight")), key=lambda k: int(k.split(".")[2])
    )
    assert tensors[last].abs().max() > 0  # it left its start (zero: no change)
    r = Renderer.from_pretrained(path)
    frames = list(r.render(r.normalize_poses(dance(3, 64))))
    assert len(frames) == 3 and frames[0].shape == (32, 32, 3)
    with pytest.raises(InputError, match="one without a face enhancer"):  # no surgery on top of one
        from train.renderer_training.surgery import load_init

        load_init(path, NetChanges(texture_channels=2))
