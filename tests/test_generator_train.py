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
