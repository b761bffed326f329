"""Music -> 21-joint 2D dance poses (the paper's model). Knows nothing of images."""
from .constants import FPS, HOP_LENGTH, SAMPLE_RATE
from .errors import InputError
from .music import FeatureStats, Music, load_music, music_features
from .poses import PoseSequence
from .skeleton import JOINTS, LIMBS, LIMB_COLOURS, N_JOINTS

__all__ = ["FPS", "HOP_LENGTH", "SAMPLE_RATE", "InputError", "FeatureStats", "Music", "load_music",
           "music_features", "PoseSequence", "JOINTS", "LIMBS", "LIMB_COLOURS", "N_JOINTS"]
