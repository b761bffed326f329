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
