"""Validation never trains: the frames a training run validates on, and their near copies
(the frames a few steps away, which at 30 fps differ by a few pixels), are never in its
training batches; the generator's validation songs are never among its training clips.

What was trained on and what was validated on is read from outside the trainer: the frame
indices of every batch the renderer's training step asks for, and the indices its validation
scores, are recorded by wrapping those two calls.
"""

from __future__ import annotations

import numpy as np
import pytest

NEAR_COPY_FRAMES = 3  # frames this close to a validation frame count as the same picture


@pytest.mark.usefixtures("one_thread")
def test_renderer_trains_on_no_validation_frame_nor_its_neighbours(tmp_path, monkeypatch):
    from renderer_fixtures import make_dancer_folder
    from renderer.networks import RendererNetConfig
    from train.renderer_training.losses import LossConfig
    from train.renderer_training import RendererTrainConfig, train, trainer

    trained, validated = set(), set()
    batch, evaluate = trainer._batch, trainer.evaluate

    def spy_batch(frames, ends, *args, **kwargs):  # the training step's batch of frame pairs
        trained.update(int(t) for t in np.ravel(ends))
        trained.update(int(t) - 1 for t in np.ravel(ends))  # each pair is (end - 1, end)
        return batch(frames, ends, *args, **kwargs)

    def spy_evaluate(gen, frames, val_idx, *args, **kwargs):
        validated.update(int(t) for t in val_idx)
        return evaluate(gen, frames, val_idx, *args, **kwargs)

    monkeypatch.setattr(trainer, "_batch", spy_batch)
    monkeypatch.setattr(trainer, "evaluate", spy_evaluate)
    dancer = make_dancer_folder(tmp_path / "dancer", n=40, size=32)
    cfg = RendererTrainConfig(
        size=32,
        steps=12,
        batch_size=4,
        val_fraction=0.25,
        val_every=6,
        log_every=6,
        sample_every=1000,
        save_every=1000,
        losses=LossConfig(gan=False),
        net=RendererNetConfig(ngf=8, n_downsample=2, n_blocks=1, outer_kernel=3, max_channels=32),
    )
    train(dancer, tmp_path / "run", cfg, progress=False)
    assert len(validated) == 10 and len(trained) > 10
    near = {t for v in validated for t in range(v - NEAR_COPY_FRAMES, v + NEAR_COPY_FRAMES + 1)}
    assert not trained & near, f"trained on validation frames or their near copies: {sorted(trained & near)}"


def test_generator_validation_songs_never_train(tmp_path):
    from train.cli import main as train_main
    from train.generator_training.trainer import load_clips

    assert (
        train_main(["synth", "--out", str(tmp_path / "set"), "--songs", "4", "--seconds", "2", "--dancer-frames", "0"])
        == 0
    )
    train, val = load_clips(tmp_path / "set", "synthetic")
    assert train and val
    assert not {c.song for c in train} & {c.song for c in val}, "a validation song is also a training song"
    # by content too: no validation frame's music or pose is a training frame's
    train_music = {row.tobytes() for c in train for row in c.features}
    train_poses = {p.tobytes() for c in train for p in c.poses.keypoints}
    assert not any(row.tobytes() in train_music for c in val for row in c.features)
    assert not any(p.tobytes() in train_poses for c in val for p in c.poses.keypoints)
