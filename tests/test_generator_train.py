"""The generator trainer: trains on windows, logs, checkpoints, resumes, exports fp16."""

from __future__ import annotations

import csv

import torch

from generator.model import GeneratorConfig
from generator.sampling import DanceGenerator
from train.generator_training.trainer import GeneratorTrainConfig, train
from train.data.windows import make_toy_clips
from tests.tiny import SMALL_GENERATOR

SMALL = dict(SMALL_GENERATOR, window=40)


def test_train_resume_and_export(tmp_path):
    before = torch.get_num_threads()
    clips, val = make_toy_clips(2, 4.0), make_toy_clips(1, 4.0, seed=3)
    tcfg = dict(batch_size=6, save_every=2, eval_every=2, val_batches=1, warmup=1)
    try:
        train("toy", tmp_path, GeneratorTrainConfig(steps=2, **tcfg), GeneratorConfig(**SMALL), clips=(clips, val))
        path = train(
            "toy",
            tmp_path,
            GeneratorTrainConfig(steps=4, **tcfg),
            GeneratorConfig(**SMALL),
            clips=(clips, val),
            resume=True,
            export=tmp_path / "fp16.safetensors",
        )
    finally:
        torch.set_num_threads(before)
    rows = list(csv.DictReader(open(tmp_path / "log.csv")))
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4]
    assert rows[-1]["val_loss"] != ""
    gen = DanceGenerator.from_pretrained(tmp_path / "fp16.safetensors")
    assert gen.styles == ["popping", "locking", "anime"] and path.is_file()
    assert (tmp_path / "fp16.safetensors").stat().st_size < path.stat().st_size


def test_init_from_a_generator_file_starts_as_that_model_with_a_move_vocabulary(tmp_path):
    """--init: a trained file seeds a new run; a move guide input it lacks grows zero columns, so
    the new model dances as the file's whatever moves it draws; a file of another architecture is
    refused with its name."""
    import pytest
    from generator.contract.errors import InputError
    from generator.model import DanceModel
    from train.generator_training.trainer import load_init

    clips, val = make_toy_clips(2, 4.0), make_toy_clips(1, 4.0, seed=3)
    before = torch.get_num_threads()
    try:
        path = train(
            "toy",
            tmp_path / "a",
            GeneratorTrainConfig(steps=2, batch_size=6, save_every=2, eval_every=2, val_batches=1, warmup=1),
            GeneratorConfig(**SMALL),
            clips=(clips, val),
        )
    finally:
        torch.set_num_threads(before)
    trained = DanceGenerator.from_pretrained(path).model
    model = DanceModel(GeneratorConfig(**SMALL, z_noise=4, noise_spans=2, moves=2))
    model.moves.codebook.normal_()
    load_init(model, path)
    music, z, c_s = torch.randn(1, 40, 36), torch.randn(1, SMALL["z_init"]), torch.randn(1, SMALL["d_model"])
    model.eval()
    with torch.no_grad():
        want = trained.generate_clip(music, c_s, z)
        for _ in range(2):
            torch.testing.assert_close(model.generate_clip(music, c_s, z, noise=model.draw_noise(1)), want)
    with pytest.raises(InputError, match="generator.safetensors.*do not fit"):
        load_init(DanceModel(GeneratorConfig(**{**SMALL, "lstm_hidden": 16})), path)


def two_dances_of_one_music(T: int = 40, B: int = 8):
    """One music, two dances: the wrists and elbows rise or fall on the same beat (half the
    batch each way) over a spread-out still body. Returns music, dance, mask, style ids, wave."""
    from generator.contract.skeleton import J

    torch.manual_seed(0)
    music = torch.randn(1, T, 36).expand(B, -1, -1)
    wave = 0.3 * torch.sin(2 * torch.pi * torch.arange(T) / 20)
    dance = torch.zeros(B, T, 21, 2)
    dance[..., 0] = torch.linspace(-0.2, 0.2, 21)
    sign = torch.tensor([1.0, -1.0]).repeat(B // 2)
    for j in ("l_wrist", "r_wrist", "l_elbow", "r_elbow"):
        dance[:, :, J[j], 1] += sign[:, None] * wave
    return music, dance.flatten(2), torch.ones(B, T, 21), torch.zeros(B, dtype=torch.long), wave


def fit(model, music, dance, mask, styles, steps: int):
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(steps):
        loss = model(music, dance, mask, dance, styles)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model


def test_a_move_vocabulary_learns_the_two_dances_of_one_music_and_a_draw_picks_one():
    """One music, two dances: with a move vocabulary (k-means codes of span motion, a code for
    each eighth of the clip, a prior over them), each draw of the prior dances one of the two
    dances span by span, coherently (not a mix), and two draws dance both of them; the prior's
    cross-entropy falls. A model whose decoder ignores the code would dance the mean."""
    from generator.model import DanceModel
    from generator.contract.skeleton import J
    from train.generator_training.trainer import fit_moves

    T = 40
    music, dance, mask, styles, wave = two_dances_of_one_music(T)
    torch.manual_seed(0)
    model = DanceModel(
        GeneratorConfig(
            **{**SMALL, "window": T},
            z_noise=4,
            noise_spans=8,
            moves=4,
            lambda_velocity=0.0,
            lambda_speed=0.0,
            lambda_kinetic=0.0,
        )
    )
    fit_moves(model, dance, seed=0)
    codes = model.moves.codes(dance)
    assert not torch.equal(codes[0], codes[1]) and torch.equal(codes[0], codes[2])  # the two dances' moves
    with torch.no_grad():
        first = float(model(music, dance, mask, dance, styles)["moves"])
    fit(model, music, dance, mask, styles, 300)
    model.eval()
    with torch.no_grad():
        last = float(model(music, dance, mask, dance, styles)["moves"])
        c_s, _ = model.style_producer(dance[:1])
        z_init = model.pose_vae.encode(dance[:1, 0])[0]
        g = torch.Generator().manual_seed(0)
        draws = torch.stack(
            [model.generate_clip(music[:1], c_s, z_init, noise=model.draw_noise(1, g))[0] for _ in range(8)]
        )
    w = draws.view(8, T, 21, 2)[:, :, J["l_wrist"], 1]
    still = wave.abs().mean()
    up, down = (w - wave).abs().mean(1), (w + wave).abs().mean(1)
    assert last < 0.5 * first, (first, last)
    assert float(torch.minimum(up, down).max()) < 0.5 * still, (up, down)  # every draw: one whole dance
    assert (up < down).any() and (down < up).any(), (up, down)  # and the draws dance both


def test_a_move_is_a_real_step_not_the_mean_of_its_cluster():
    """Each code is a training span itself (the member nearest its k-means centroid), so a move of
    steps to the left and to the right still steps, where the centroid of the same spans, their
    mean, would keep the hips on the spot."""
    from generator.model import DanceModel
    from generator.contract.skeleton import J
    from train.generator_training.trainer import fit_moves

    T, spans = 40, 2
    t = torch.linspace(0, 1, T)
    gen = torch.Generator().manual_seed(0)
    base = torch.randn(1, 1, 21, 2, generator=gen) * 0.1
    side = torch.tensor([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])[:, None, None]
    dance = base.expand(6, T, 21, 2).clone()
    dance[..., 0] += 0.2 * side * t[None, :, None]  # the whole body steps left or right
    dance = dance + 0.002 * torch.randn(dance.shape, generator=gen)
    dance = dance.flatten(2)
    hip = J["mid_hip"]
    model = DanceModel(GeneratorConfig(**{**SMALL, "window": T}, z_noise=4, noise_spans=spans, moves=1))
    fit_moves(model, dance, seed=0)
    code = model.moves.codebook[0].view(model.moves.SAMPLES, 21, 2)
    motion = model.moves.span_motion(dance).flatten(0, 1)
    assert float((motion - model.moves.codebook[0]).abs().max(-1).values.min()) < 1e-6  # a span itself
    assert float((code[-1, hip, 0] - code[0, hip, 0]).abs()) > 0.05  # that steps
    assert float((motion.mean(0).view(-1, 21, 2)[-1, hip, 0] - motion.mean(0).view(-1, 21, 2)[0, hip, 0]).abs()) < 0.05


def test_the_prior_term_puts_the_free_terms_on_a_dance_of_drawn_moves():
    """--lambda-prior: with a move vocabulary the loss also holds the whole-body terms (speed,
    travel, spread, spectrum) of the dance of moves drawn from the prior, at that weight."""
    from generator.model import DanceModel

    T = 40
    music, dance, mask, styles, _ = two_dances_of_one_music(T)
    torch.manual_seed(0)
    model = DanceModel(
        GeneratorConfig(
            **{**SMALL, "window": T}, z_noise=4, noise_spans=4, moves=2, lambda_spread=1.0, lambda_prior=0.0
        )
    )
    model.moves.codebook.normal_()
    model.eval()
    losses = []
    for weight in (0.0, 2.0):
        model.cfg.lambda_prior = weight
        torch.manual_seed(1)
        with torch.no_grad():
            losses.append(model(music, dance, mask, dance, styles))
    off, on = losses
    assert "prior" not in off and float(on["prior"]) > 0
    torch.testing.assert_close(on["loss"], off["loss"] + 2.0 * on["prior"])


def test_a_fresh_decoder_starts_afresh_and_keeps_the_rest_of_the_init_file(tmp_path):
    """--init W --fresh-decoder: the music encoder, pose VAE and style producer come from W, the
    Bi-LSTM decoder is a new one (so it can learn a new input, as a trained one would not)."""
    clips, val = make_toy_clips(2, 4.0), make_toy_clips(1, 4.0, seed=3)
    tcfg = dict(batch_size=6, save_every=1, eval_every=1, val_batches=1, warmup=1)
    before = torch.get_num_threads()
    try:
        first = train(
            "toy", tmp_path / "a", GeneratorTrainConfig(steps=2, **tcfg), GeneratorConfig(**SMALL), clips=(clips, val)
        )
        second = train(
            "toy",
            tmp_path / "b",
            GeneratorTrainConfig(steps=1, lr=1e-12, **tcfg),
            GeneratorConfig(**SMALL),
            clips=(clips, val),
            init=first,
            fresh_decoder=True,
        )
    finally:
        torch.set_num_threads(before)
    a, b = (DanceGenerator.from_pretrained(p).model.state_dict() for p in (first, second))
    for name in a:
        if (
            name.startswith(("music_encoder.", "pose_vae.", "style_producer."))
            and "running_" not in name
            and "num_batches" not in name
        ):
            torch.testing.assert_close(a[name], b[name], atol=1e-6, rtol=0)
    moved = [name for name in a if name.startswith("decoder.") and (a[name] - b[name]).abs().max() > 1e-3]
    assert "decoder.lstm.weight_ih_l0" in moved and "decoder.out.weight" in moved
