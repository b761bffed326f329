"""Renderer training, one file a job: ``data`` (a dancer folder in memory), ``surgery`` (loading a
trained network to fine-tune, changing its architecture with its weights carried over,
freezing), ``samples`` (held-out frames, metrics and sample grids), ``export`` (the shipped
weights file) and ``trainer`` (the configuration and the loop)."""

from train.renderer_training.trainer import PRESETS, WEIGHTS_NAME, RendererTrainConfig, preset, train

__all__ = ["PRESETS", "WEIGHTS_NAME", "RendererTrainConfig", "preset", "train"]
