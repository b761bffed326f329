"""``GeneratorConfig``: the dance model's architecture, its loss weights and long-term
generation's setting, one field each; a weights file stores it as its config (the schema the
file is checked against is derived from these fields, ``generator.contract.config_check``)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from generator.contract import config_check
from generator.contract.constants import N_FEATURES


@dataclass
class GeneratorConfig:
    n_features: int = N_FEATURES
    d_model: int = 64  # music encoder width = GRU size of the style producer (d_gru)
    n_heads: int = 4
    n_layers: int = 2
    d_ff: int = 128
    dropout: float = 0.1
    z_init: int = 16  # initial-pose latent size
    vae_hidden: int = 128
    conv_channels: tuple = (16, 16)
    d_w: int = 16  # prototypes in the style memory W (d_w x d_gru)
    style_heads: int = 4
    lstm_hidden: int = 64
    lstm_layers: int = 2
    window: int = 120  # frames per training window and per generated clip (4 s)
    fps: float = 30.0
    lambda_rcon_init: float = 1.0
    lambda_kl_init: float = 2e-4  # L1 is a mean over 42 numbers, KL a sum over z: a larger weight collapses z_init
    lambda_style: float = 0.5
    lambda_velocity: float = 1.0  # L1 on frame-to-frame motion (our addition; see docs/generator.md)
    lambda_speed: float = 1.0  # L1 on each joint's speed |v| (our addition): unlike velocity, its
    # best constant guess is not 0, so the dance keeps moving in time
    lambda_kinetic: float = 0.2  # L1 on log of the body's mean joint speed per frame (our addition): the
    # whole-body speed is predictable from the music where single joints are
    # not, and its log makes the near-stops on the beats count
    kinetic_eps: float = 0.002  # body heights a frame (0.06 heights/s): speeds below this are "stopped"
    margin: float = 1.0  # contrastive margin m of Eq. 5
    residual_init: bool = True  # poses = VAE-decoded initial pose + the Bi-LSTM's output (our addition)
    style_gain: float = 8.0  # c_s goes through a linear map (orthogonal init, this gain) before it is
    # added to z_m; 0 = added as is (without it the decoder ignored c_s)
    kinematic: bool = False  # the decoder outputs the mid hip and 20 bone directions; forward kinematics
    # with the bone lengths of the clip's initial pose gives the joints, so limbs
    # cannot stretch (our addition)
    lambda_adv: float = (
        0.0  # weight of the sequence discriminator's loss (training only, train.generator_training.motion_gan)
    )
    lambda_style_cls: float = 0.0  # weight of the style critic's cross-entropy on the output (training only,
    # train.generator_training.motion_gan.MotionStyleClassifier)
    lambda_spread: float = 0.0  # L1 on each joint's range over the window (spread_l1; our addition)
    lambda_feet: float = 0.0  # feet on the floor and standing feet still (feet_l1; our addition)
    lambda_spectrum: float = 0.0  # L1 on the log magnitude spectrum of each joint's motion (spectrum_log_l1;
    # our addition): phase-free, so travel and steps pay where they fall
    lambda_root: float = 1.0  # weight of the mid hip's own path in the pose L1 (pose_l1; our addition)
    lambda_accel: float = 0.0  # L1 on each joint's |acceleration| (our addition): the speed and kinetic terms
    # pay for speed, the position L1 for leaving the mean pose, so without it the
    # cheapest speed is jitter on the spot (hip power above 4 Hz: 33 % vs 1 %)
    lambda_travel: float = 0.0  # L1 on how far each joint gets in travel_lags frames (our addition): like the
    # speed term it is sign-free, so stepping left or right both pay, but jitter
    # on the spot does not: it makes the hips travel and the feet step
    travel_lags: tuple = (10, 30)
    z_noise: int = 0  # width of the decoder's move guide (our addition; 0 with no move vocabulary)
    lambda_prior: float = 0.0  # weight of the terms any dance of the music must meet (whole-body log speed,
    # travel, spread, spectrum) on the dance of moves drawn from the prior: only
    # the target's own moves' dance is compared with the target, so without it a
    # prior draw may dance less
    noise_spans: int = 1  # spans of a clip, each danced to a move of its own (with moves > 0),
    # so the moves say which move comes when
    moves: int = 0  # a move vocabulary of this many codes (our addition; 0: off): in training each
    # span's guide is the target's move there (the training span nearest its
    # k-means centroid of span motion: a real move, since a mean of steps to the
    # left and to the right stands still), and a prior learns p(move | music,
    # style, previous move); generation draws the moves from it with the seed
    lambda_moves: float = 1.0  # weight of that prior's cross-entropy
    lambda_follow: float = 0.0  # weight of an L1 between the body shape (joints about each frame's mid hip) of a
    # prior draw's dance and of its drawn moves' codes: the dance that generation
    # makes must dance the moves it drew
    home_pull: float = 0.0  # long-term generation (our addition): each clip after the first takes this
    # fraction of the mid hip's sideways offset from where the song began back home,
    # on the clip's own steps toward home (0: clips chain freely and the hips
    # random-walk over a song; see DanceGenerator._pull_home)
    styles: list = field(default_factory=list)

    @classmethod
    def from_dict(cls, d: dict) -> "GeneratorConfig":
        known = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        known.setdefault("residual_init", False)  # files written before these options existed
        known.setdefault("style_gain", 0.0)
        known.setdefault("lambda_speed", 0.0)
        known.setdefault("lambda_kinetic", 0.0)
        known.setdefault("kinematic", False)
        known.setdefault("z_noise", 0)
        if "conv_channels" in known:
            known["conv_channels"] = tuple(known["conv_channels"])
        if "travel_lags" in known:
            known["travel_lags"] = tuple(known["travel_lags"])
        return cls(**known)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["conv_channels"] = list(self.conv_channels)
        d["travel_lags"] = list(self.travel_lags)
        return d


config_check.register("generator", GeneratorConfig)  # the weights' config schema, from these fields
