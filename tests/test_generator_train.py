"""The generator trainer: trains on windows, logs, checkpoints, resumes, exports fp16."""
from __future__ import annotations

import csv

import torch

from generator.model import GeneratorConfig
from generator.sampling import DanceGenerator
from train.generator_training import GeneratorTrainConfig, train
from train.windows import make_toy_clips

SMALL = dict(d_model=32, n_heads=2, n_layers=1, d_ff=64, z_init=8, vae_hidden=64, conv_channels=(8, 8),
             d_w=8, style_heads=2, lstm_hidden=32, lstm_layers=1, window=40, dropout=0.0)


def test_train_resume_and_export(tmp_path):
    before = torch.get_num_threads()
    clips, val = make_toy_clips(2, 4.0), make_toy_clips(1, 4.0, seed=3)
    tcfg = dict(batch_size=6, save_every=2, eval_every=2, val_batches=1, warmup=1)
    try:
        train("toy", tmp_path, GeneratorTrainConfig(steps=2, **tcfg), GeneratorConfig(**SMALL), clips=(clips, val))
        path = train("toy", tmp_path, GeneratorTrainConfig(steps=4, **tcfg), GeneratorConfig(**SMALL), clips=(clips, val),
                     resume=True, export=tmp_path / "fp16.safetensors")
    finally:
        torch.set_num_threads(before)
    rows = list(csv.DictReader(open(tmp_path / "log.csv")))
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4]
    assert rows[-1]["val_loss"] != ""
    gen = DanceGenerator.from_pretrained(tmp_path / "fp16.safetensors")
    assert gen.styles == ["popping", "locking", "anime"] and path.is_file()
    assert (tmp_path / "fp16.safetensors").stat().st_size < path.stat().st_size


def test_a_resumed_run_can_add_a_noise_input_and_starts_as_the_trained_model(tmp_path):
    """Resuming with --z-noise N on a run trained without noise widens the LSTM's input weights
    (and their Adam moments) with zero columns: the resumed model is the trained one (any noise,
    same dance) until it learns to use the noise; a smaller N than the run's is refused."""
    import pytest
    from generator.contract.errors import InputError
    from train.checkpoint import read_checkpoint
    from train.generator_training import widen_noise_input
    clips, val = make_toy_clips(2, 4.0), make_toy_clips(1, 4.0, seed=3)
    tcfg = dict(batch_size=6, save_every=2, eval_every=2, val_batches=1, warmup=1)
    before = torch.get_num_threads()
    try:
        train("toy", tmp_path, GeneratorTrainConfig(steps=2, **tcfg), GeneratorConfig(**SMALL), clips=(clips, val))
        noisy = GeneratorConfig(**SMALL, z_noise=4)
        from generator.model import DanceModel
        assert widen_noise_input(tmp_path, DanceModel(noisy))
        assert not widen_noise_input(tmp_path, DanceModel(noisy))      # already wide: untouched
        _, state = read_checkpoint(tmp_path / "checkpoint.safetensors")
        w = state["models"]["model"]["decoder.lstm.weight_ih_l0"]
        assert w.shape[1] == SMALL["d_model"] + SMALL["z_init"] + 4 and float(w[:, -4:].abs().max()) == 0.0
        # The widened checkpoint resumes; at its first step the noise changes nothing yet.
        model = DanceModel(noisy)
        model.load_state_dict(state["models"]["model"])
        music = torch.randn(1, 40, 36)
        z = torch.zeros(1, SMALL["z_init"])
        c_s = torch.zeros(1, SMALL["d_model"])
        with torch.no_grad():
            a = model.generate_clip(music, c_s, z, noise=torch.randn(1, 4))
            b = model.generate_clip(music, c_s, z, noise=torch.randn(1, 4))
        torch.testing.assert_close(a, b)
        path = train("toy", tmp_path, GeneratorTrainConfig(steps=4, **tcfg), GeneratorConfig(**SMALL, z_noise=4, best_of=2),
                     clips=(clips, val), resume=True)
        assert DanceGenerator.from_pretrained(path).cfg.z_noise == 4
        with pytest.raises(InputError, match="z-noise"):
            widen_noise_input(tmp_path, DanceModel(GeneratorConfig(**SMALL, z_noise=2)))
    finally:
        torch.set_num_threads(before)


def test_init_from_a_generator_file_starts_as_that_model_with_a_noise_input_and_encoder(tmp_path):
    """--init: a trained file seeds a new run; a noise input it lacks grows zero columns and the
    noise encoder starts as the prior, so the new model dances as the file's for any noise; a
    file of another architecture is refused with its name."""
    import pytest
    from generator.contract.errors import InputError
    from generator.model import DanceModel
    from train.generator_training import load_init
    clips, val = make_toy_clips(2, 4.0), make_toy_clips(1, 4.0, seed=3)
    before = torch.get_num_threads()
    try:
        path = train("toy", tmp_path / "a", GeneratorTrainConfig(steps=2, batch_size=6, save_every=2, eval_every=2,
                                                                 val_batches=1, warmup=1),
                     GeneratorConfig(**SMALL), clips=(clips, val))
    finally:
        torch.set_num_threads(before)
    trained = DanceGenerator.from_pretrained(path).model
    model = DanceModel(GeneratorConfig(**SMALL, z_noise=4, noise_posterior=True))
    load_init(model, path)
    music, z, c_s = torch.randn(1, 40, 36), torch.randn(1, SMALL["z_init"]), torch.randn(1, SMALL["d_model"])
    model.eval()
    with torch.no_grad():
        want = trained.generate_clip(music, c_s, z)
        for _ in range(2):
            torch.testing.assert_close(model.generate_clip(music, c_s, z, noise=torch.randn(1, 4)), want)
        mean, logvar = model.noise_posterior(want, music)
    assert float(mean.abs().max()) == 0.0 and float(logvar.abs().max()) == 0.0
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


def test_a_noise_posterior_learns_the_two_dances_of_one_music():
    """One music, two dances (the wrists rise or fall on the same beat): an L1 model without a
    noise encoder learns their mean, whatever its noise: still wrists. With one (a conditional
    VAE, a draw for each eighth of the clip), noise drawn from N(0, I) dances: the wrists of each
    draw keep to one of the two dances span by span, and two draws differ."""
    from generator.model import DanceModel
    from generator.contract.skeleton import J
    T = 40
    music, dance, mask, styles, wave = two_dances_of_one_music(T)
    losses = dict(lambda_velocity=0.0, lambda_speed=0.0, lambda_kinetic=0.0)

    def wrists(posterior: bool) -> torch.Tensor:
        torch.manual_seed(0)
        model = fit(DanceModel(GeneratorConfig(**{**SMALL, "window": T}, z_noise=4, noise_posterior=posterior,
                                               noise_spans=8, lambda_kl_noise=1e-4, **losses)),
                    music, dance, mask, styles, 300)
        model.eval()
        with torch.no_grad():
            c_s, _ = model.style_producer(dance[:1])
            z_init = model.pose_vae.encode(dance[:1, 0])[0]
            draws = [model.generate_clip(music[:1], c_s, z_init, noise=torch.randn(model.noise_shape(1)))
                     for _ in range(8)]
        return torch.stack(draws)[:, 0].view(8, T, 21, 2)[:, :, J["l_wrist"], 1]   # (draws, T)

    still = wave.abs().mean()             # how far still wrists are from either dance
    off = lambda w: torch.minimum((w - wave).abs(), (w + wave).abs()).mean(1)   # noqa: E731
    plain, cvae = wrists(False), wrists(True)
    assert float(off(plain).min()) > 0.9 * still                   # every draw: the mean, still wrists
    assert float(off(cvae).mean()) < 0.6 * still and float(off(cvae).max()) < 0.75 * still, off(cvae)  # they dance
    assert float((cvae[0] - cvae[1:]).abs().mean(1).min()) > 0.5 * still   # and no two alike


def test_the_prior_term_makes_a_prior_draw_move_like_the_posterior_draw():
    """With a weak KL the noise encoder drifts from N(0, I): the dance of a prior draw (what
    generation uses) then misses the whole-body terms (speed, spread) that the posterior's dance,
    the only one compared with the target, meets. --lambda-prior puts those terms on the prior
    draw too, and its dance then meets them as well as the posterior's."""
    import dataclasses
    from generator.model import DanceModel
    T = 40
    music, dance, mask, styles, _ = two_dances_of_one_music(T)

    def terms(lambda_prior: float) -> tuple[float, float]:
        torch.manual_seed(0)
        cfg = GeneratorConfig(**{**SMALL, "window": T}, z_noise=4, noise_posterior=True, noise_spans=8,
                              lambda_kl_noise=1e-6, lambda_velocity=0.0, lambda_speed=0.0, lambda_kinetic=1.0,
                              lambda_spread=1.0, lambda_prior=lambda_prior)
        model = fit(DanceModel(cfg), music, dance, mask, styles, 150)
        model.cfg = dataclasses.replace(cfg, lambda_prior=1.0)      # report the prior term either way
        torch.manual_seed(1)
        with torch.no_grad():
            out = [model(music, dance, mask, dance, styles) for _ in range(4)]
        prior = sum(float(o["prior"]) for o in out) / 4
        posterior = sum(float(model._weighted(o)) for o in out) / 4
        return prior, posterior

    (prior_off, posterior_off), (prior_on, posterior_on) = terms(0.0), terms(1.0)
    assert prior_off > 1.8 * posterior_off, (prior_off, posterior_off)     # the prior draw dances less
    assert prior_on < 1.2 * posterior_on, (prior_on, posterior_on)         # trained: as well as the posterior's
    assert prior_on < 0.6 * prior_off


def test_a_move_vocabulary_learns_the_two_dances_of_one_music_and_a_draw_picks_one():
    """One music, two dances: with a move vocabulary (k-means codes of span motion, a code for
    each eighth of the clip, a prior over them), each draw of the prior dances one of the two
    dances span by span, coherently (not a mix), and two draws dance both of them; the prior's
    cross-entropy falls. A model whose decoder ignores the code would dance the mean."""
    from generator.model import DanceModel
    from generator.contract.skeleton import J
    from train.generator_training import fit_moves
    T = 40
    music, dance, mask, styles, wave = two_dances_of_one_music(T)
    torch.manual_seed(0)
    model = DanceModel(GeneratorConfig(**{**SMALL, "window": T}, z_noise=4, noise_spans=8, moves=4,
                                       lambda_velocity=0.0, lambda_speed=0.0, lambda_kinetic=0.0))
    fit_moves(model, dance, seed=0)
    codes = model.moves.codes(dance)
    assert not torch.equal(codes[0], codes[1]) and torch.equal(codes[0], codes[2])   # the two dances' moves
    with torch.no_grad():
        first = float(model(music, dance, mask, dance, styles)["moves"])
    fit(model, music, dance, mask, styles, 300)
    model.eval()
    with torch.no_grad():
        last = float(model(music, dance, mask, dance, styles)["moves"])
        c_s, _ = model.style_producer(dance[:1])
        z_init = model.pose_vae.encode(dance[:1, 0])[0]
        g = torch.Generator().manual_seed(0)
        draws = torch.stack([model.generate_clip(music[:1], c_s, z_init, noise=model.draw_noise(1, g))[0]
                             for _ in range(8)])
    w = draws.view(8, T, 21, 2)[:, :, J["l_wrist"], 1]
    still = wave.abs().mean()
    up, down = (w - wave).abs().mean(1), (w + wave).abs().mean(1)
    assert last < 0.5 * first, (first, last)
    assert float(torch.minimum(up, down).max()) < 0.5 * still, (up, down)    # every draw: one whole dance
    assert (up < down).any() and (down < up).any(), (up, down)               # and the draws dance both


def test_a_medoid_move_is_a_real_step_where_a_mean_move_stands_still():
    """--move-codebook medoid: each code is a training span itself, so a move of steps to the
    left and to the right still steps; the k-means centroid of the same spans is their mean,
    whose hips stay on the spot."""
    from generator.model import DanceModel
    from generator.contract.skeleton import J
    from train.generator_training import fit_moves
    T, spans = 40, 2
    t = torch.linspace(0, 1, T)
    gen = torch.Generator().manual_seed(0)
    base = torch.randn(1, 1, 21, 2, generator=gen) * 0.1
    side = torch.tensor([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])[:, None, None]
    dance = base.expand(6, T, 21, 2).clone()
    dance[..., 0] += 0.2 * side * t[None, :, None]            # the whole body steps left or right
    dance = dance + 0.002 * torch.randn(dance.shape, generator=gen)
    dance = dance.flatten(2)
    hip = J["mid_hip"]
    for kind, steps in (("mean", False), ("medoid", True)):
        model = DanceModel(GeneratorConfig(**{**SMALL, "window": T}, z_noise=4, noise_spans=spans, moves=1,
                                           move_codebook=kind))
        fit_moves(model, dance, seed=0)
        code = model.moves.codebook[0].view(model.moves.SAMPLES, 21, 2)
        travel = float((code[-1, hip, 0] - code[0, hip, 0]).abs())
        motion = model.moves.span_motion(dance).flatten(0, 1)
        is_a_span = bool((motion - model.moves.codebook[0]).abs().max(-1).values.min() < 1e-6)
        assert is_a_span == steps, kind
        assert (travel > 0.05) == steps, (kind, travel)


def test_a_shape_guide_shows_the_body_and_leaves_the_hips_path_to_the_decoder():
    """--move-guide shape: two moves that hold the body alike, one on the spot and one stepping
    sideways, give the decoder the same guide; the motion guide tells them apart."""
    from generator.model import DanceModel
    T = 40
    torch.manual_seed(0)
    body = torch.randn(1, 21, 2).expand(5, 21, 2) * 0.1       # 5 sampled frames of one held pose
    step = torch.zeros(5, 1, 2)
    step[:, 0, 0] = torch.linspace(0, 0.3, 5)                 # the whole body moves right
    codes = torch.stack([body.flatten(), (body + step).flatten()])
    for guide, same in (("shape", True), ("motion", False)):
        model = DanceModel(GeneratorConfig(**{**SMALL, "window": T}, z_noise=4, noise_spans=2, moves=2,
                                           move_guide=guide))
        model.moves.codebook.copy_(codes)
        with torch.no_grad():
            a, b = model.moves.guide(torch.tensor([[0, 0]]), T), model.moves.guide(torch.tensor([[1, 1]]), T)
        assert torch.allclose(a, b, atol=1e-6) == same, guide


def test_a_fresh_decoder_starts_afresh_and_keeps_the_rest_of_the_init_file(tmp_path):
    """--init W --fresh-decoder: the music encoder, pose VAE and style producer come from W, the
    Bi-LSTM decoder is a new one (so it can learn a new input, as a trained one would not)."""
    clips, val = make_toy_clips(2, 4.0), make_toy_clips(1, 4.0, seed=3)
    tcfg = dict(batch_size=6, save_every=1, eval_every=1, val_batches=1, warmup=1)
    before = torch.get_num_threads()
    try:
        first = train("toy", tmp_path / "a", GeneratorTrainConfig(steps=2, **tcfg), GeneratorConfig(**SMALL),
                      clips=(clips, val))
        second = train("toy", tmp_path / "b", GeneratorTrainConfig(steps=1, lr=1e-12, **tcfg),
                       GeneratorConfig(**SMALL), clips=(clips, val), init=first, fresh_decoder=True)
    finally:
        torch.set_num_threads(before)
    a, b = (DanceGenerator.from_pretrained(p).model.state_dict() for p in (first, second))
    for name in a:
        if name.startswith(("music_encoder.", "pose_vae.", "style_producer.")) and "running_" not in name and "num_batches" not in name:
            torch.testing.assert_close(a[name], b[name], atol=1e-6, rtol=0)
    moved = [name for name in a if name.startswith("decoder.") and (a[name] - b[name]).abs().max() > 1e-3]
    assert "decoder.lstm.weight_ih_l0" in moved and "decoder.out.weight" in moved
