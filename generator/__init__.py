"""Music -> 21-joint 2D dance poses (the paper's model). Knows nothing of images."""

from generator.contract.constants import FPS, HOP_LENGTH, SAMPLE_RATE
from generator.contract.errors import InputError
from generator.music import FeatureStats, Music, load_music, music_features
from generator.contract.poses import PoseSequence
from generator.contract.skeleton import JOINTS, LIMBS, LIMB_COLOURS, N_JOINTS

__all__ = [
    "FPS",
    "HOP_LENGTH",
    "SAMPLE_RATE",
    "InputError",
    "FeatureStats",
    "Music",
    "load_music",
    "music_features",
    "PoseSequence",
    "DanceGenerator",
    "JOINTS",
    "LIMBS",
    "LIMB_COLOURS",
    "N_JOINTS",
]


def __getattr__(name):
    # Lazy, so that importing the music or pose code does not import torch.
    if name == "DanceGenerator":
        from generator.sampling import DanceGenerator

        return DanceGenerator
    raise AttributeError(f"module 'generator' has no attribute {name!r}")
