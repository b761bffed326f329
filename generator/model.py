"""The paper's music-to-dance model (sections 4.1-4.3): a transformer music encoder, an
initial-pose VAE, a style embedding producer (2-D convs + GRU over motion differences,
attention over a learnable style memory) and a Bi-LSTM dance decoder, with the losses of
Eq. 1-6. Poses are body-centred normalized units (``generator.contract.skeleton.normalize``),
flattened to 42 numbers a frame (x0, y0, x1, y1, ...)."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from generator.contract import config_check
from generator.contract.constants import N_FEATURES
from generator.contract.skeleton import J, LIMBS, N_JOINTS

POSE_DIM = 2 * N_JOINTS


def _kinematic_tree() -> tuple[tuple[int, int], ...]:
    """(parent, child) bones in an order where each parent is placed before its child,
    rooted at the mid hip (the LIMBS tree, with neck -> mid hip turned round)."""
    edges = [(a, b) for a, b in LIMBS]
    placed, order = {J["mid_hip"]}, []
    while len(order) < len(edges):
        for a, b in edges:
            if (a, b) in order or (b, a) in order:
                continue
            if a in placed:
                order.append((a, b))
                placed.add(b)
            elif b in placed:
                order.append((b, a))
                placed.add(a)
    return tuple(order)


KINEMATIC_TREE = _kinematic_tree()


@dataclass
class GeneratorConfig:
    n_features: int = N_FEATURES
    d_model: int = 64             # music encoder width = GRU size of the style producer (d_gru)
    n_heads: int = 4
    n_layers: int = 2
    d_ff: int = 128
    dropout: float = 0.1
    z_init: int = 16              # initial-pose latent size
    vae_hidden: int = 128
    conv_channels: tuple = (16, 16)
    d_w: int = 16                 # prototypes in the style memory W (d_w x d_gru)
    style_heads: int = 4
    lstm_hidden: int = 64
    lstm_layers: int = 2
    window: int = 120             # frames per training window and per generated clip (4 s)
    fps: float = 30.0
    lambda_rcon_init: float = 1.0
    lambda_kl_init: float = 2e-4   # L1 is a mean over 42 numbers, KL a sum over z: a larger weight collapses z_init
    lambda_style: float = 0.5
    lambda_velocity: float = 1.0  # L1 on frame-to-frame motion (our addition; see docs/generator.md)
    lambda_speed: float = 1.0     # L1 on each joint's speed |v| (our addition): unlike velocity, its
                                  # best constant guess is not 0, so the dance keeps moving in time
    lambda_kinetic: float = 0.2   # L1 on log of the body's mean joint speed per frame (our addition): the
                                  # whole-body speed is predictable from the music where single joints are
                                  # not, and its log makes the near-stops on the beats count
    kinetic_eps: float = 0.002    # body heights a frame (0.06 heights/s): speeds below this are "stopped"
    margin: float = 1.0           # contrastive margin m of Eq. 5
    residual_init: bool = True    # poses = VAE-decoded initial pose + the Bi-LSTM's output (our addition)
    style_gain: float = 8.0       # c_s goes through a linear map (orthogonal init, this gain) before it is
                                  # added to z_m; 0 = added as is (without it the decoder ignored c_s)
    kinematic: bool = False       # the decoder outputs the mid hip and 20 bone directions; forward kinematics
                                  # with the bone lengths of the clip's initial pose gives the joints, so limbs
                                  # cannot stretch (our addition)
    lambda_adv: float = 0.0       # weight of the sequence discriminator's loss (training only, train.generator_training.motion_gan)
    lambda_style_cls: float = 0.0  # weight of the style critic's cross-entropy on the output (training only,
                                   # train.generator_training.motion_gan.MotionStyleClassifier)
    lambda_spread: float = 0.0    # L1 on each joint's range over the window (spread_l1; our addition)
    lambda_feet: float = 0.0      # feet on the floor and standing feet still (feet_l1; our addition)
    lambda_spectrum: float = 0.0  # L1 on the log magnitude spectrum of each joint's motion (spectrum_log_l1;
                                  # our addition): phase-free, so travel and steps pay where they fall
    lambda_root: float = 1.0      # weight of the mid hip's own path in the pose L1 (pose_l1; our addition)
    lambda_accel: float = 0.0     # L1 on each joint's |acceleration| (our addition): the speed and kinetic terms
                                  # pay for speed, the position L1 for leaving the mean pose, so without it the
                                  # cheapest speed is jitter on the spot (hip power above 4 Hz: 33 % vs 1 %)
    lambda_travel: float = 0.0    # L1 on how far each joint gets in travel_lags frames (our addition): like the
                                  # speed term it is sign-free, so stepping left or right both pay, but jitter
                                  # on the spot does not: it makes the hips travel and the feet step
    travel_lags: tuple = (10, 30)
    z_noise: int = 0              # width of the decoder's move guide (our addition; 0 with no move vocabulary)
    lambda_prior: float = 0.0     # weight of the terms any dance of the music must meet (whole-body log speed,
                                  # travel, spread, spectrum) on the dance of moves drawn from the prior: only
                                  # the target's own moves' dance is compared with the target, so without it a
                                  # prior draw may dance less
    noise_spans: int = 1          # spans of a clip, each danced to a move of its own (with moves > 0),
                                  # so the moves say which move comes when
    moves: int = 0                # a move vocabulary of this many codes (our addition; 0: off): in training each
                                  # span's guide is the target's move there (the training span nearest its
                                  # k-means centroid of span motion: a real move, since a mean of steps to the
                                  # left and to the right stands still), and a prior learns p(move | music,
                                  # style, previous move); generation draws the moves from it with the seed
    lambda_moves: float = 1.0     # weight of that prior's cross-entropy
    lambda_follow: float = 0.0    # weight of an L1 between the body shape (joints about each frame's mid hip) of a
                                  # prior draw's dance and of its drawn moves' codes: the dance that generation
                                  # makes must dance the moves it drew
    home_pull: float = 0.0        # long-term generation (our addition): each clip after the first takes this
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


config_check.register("generator", GeneratorConfig)   # the weights' config schema, from these fields


def sinusoidal_positions(T: int, d: int, device=None) -> torch.Tensor:
    pos = torch.arange(T, device=device, dtype=torch.float32)[:, None]
    div = torch.exp(torch.arange(0, d, 2, device=device, dtype=torch.float32) * (-math.log(10000.0) / d))
    pe = torch.zeros(T, d, device=device)
    pe[:, 0::2] = torch.sin(pos * div)
    pe[:, 1::2] = torch.cos(pos * div[: d // 2])
    return pe


class MusicEncoder(nn.Module):
    """(B, T, 36) standardised features -> z_m (B, T, d_model)."""

    def __init__(self, cfg: GeneratorConfig):
        super().__init__()
        self.inp = nn.Linear(cfg.n_features, cfg.d_model)
        layer = nn.TransformerEncoderLayer(cfg.d_model, cfg.n_heads, cfg.d_ff, cfg.dropout,
                                           batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, cfg.n_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(cfg.d_model)

    def forward(self, music: torch.Tensor) -> torch.Tensor:
        x = self.inp(music) + sinusoidal_positions(music.shape[1], self.inp.out_features, music.device)
        return self.norm(self.encoder(x))


class InitialPoseVAE(nn.Module):
    """One pose (B, 42) <-> z_init (B, z) with z_init ~ N(0, I) (Eq. 1)."""

    def __init__(self, cfg: GeneratorConfig):
        super().__init__()
        h, z = cfg.vae_hidden, cfg.z_init
        self.encoder = nn.Sequential(nn.Linear(POSE_DIM, h), nn.SiLU(), nn.Linear(h, h), nn.SiLU(),
                                     nn.Linear(h, 2 * z))
        self.decoder = nn.Sequential(nn.Linear(z, h), nn.SiLU(), nn.Linear(h, h), nn.SiLU(),
                                     nn.Linear(h, POSE_DIM))

    def encode(self, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, logvar = self.encoder(pose).chunk(2, dim=-1)
        return mu, logvar.clamp(-10, 10)

    @staticmethod
    def sample(mu, logvar, generator: torch.Generator | None = None):
        eps = torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
        return mu + eps * torch.exp(0.5 * logvar)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        return self.decoder(z)

    def losses(self, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(L1 reconstruction, KL to N(0, I), sampled z) for a batch of poses."""
        mu, logvar = self.encode(pose)
        z = self.sample(mu, logvar) if self.training else mu
        recon = (self.decode(z) - pose).abs().mean()
        kl = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp()).sum(-1)).mean()
        return recon, kl, z


class StyleEmbeddingProducer(nn.Module):
    """Reference clip (B, T, 42) -> |D(t+1) - D(t)| -> 2-D convs over (time x joints) + GRU
    -> z_motion (B, d_gru); attention of z_motion over the style memory W gives prototype
    weights attn (B, d_w) and the style embedding c_s = attn W (B, d_gru) (Eq. 3)."""

    def __init__(self, cfg: GeneratorConfig):
        super().__init__()
        convs, c_in = [], 2  # x and y motion as two channels of a (time x joints) image
        for c in cfg.conv_channels:
            convs += [nn.Conv2d(c_in, c, kernel_size=3, stride=(2, 1), padding=1), nn.BatchNorm2d(c), nn.SiLU()]
            c_in = c
        self.convs = nn.Sequential(*convs)
        self.gru = nn.GRU(c_in * N_JOINTS, cfg.d_model, batch_first=True)
        self.memory = nn.Parameter(torch.randn(cfg.d_w, cfg.d_model) / math.sqrt(cfg.d_model))
        self.heads = cfg.style_heads
        self.q = nn.Linear(cfg.d_model, cfg.d_model)
        self.k = nn.Linear(cfg.d_model, cfg.d_model)
        self.motion_scale = 30.0  # per-frame motion in body heights is ~0.01: bring it to ~1

    def motion(self, clip: torch.Tensor) -> torch.Tensor:
        """z_motion (B, d_gru) of clips (B, T, 42), T >= 2."""
        diff = (clip[:, 1:] - clip[:, :-1]).abs() * self.motion_scale       # (B, T-1, 42)
        B, T1, _ = diff.shape
        x = diff.view(B, T1, N_JOINTS, 2).permute(0, 3, 1, 2)               # (B, 2, T-1, 21)
        x = self.convs(x)                                                   # (B, C, T', 21)
        x = x.permute(0, 2, 1, 3).flatten(2)                                # (B, T', C*21)
        _, h = self.gru(x)
        return h[-1]

    def attention(self, z_motion: torch.Tensor) -> torch.Tensor:
        """Prototype weights (B, d_w), heads averaged; each row sums to 1."""
        B, d = z_motion.shape
        dh = d // self.heads
        q = self.q(z_motion).view(B, self.heads, 1, dh)
        k = self.k(self.memory).view(-1, self.heads, dh).transpose(0, 1)    # (h, d_w, dh)
        logits = (q @ k.transpose(-1, -2)).squeeze(2) / math.sqrt(dh)       # (B, h, d_w)
        return logits.softmax(-1).mean(1)

    def embed_weights(self, attn: torch.Tensor) -> torch.Tensor:
        return attn @ self.memory

    def forward(self, clip: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        attn = self.attention(self.motion(clip))
        return self.embed_weights(attn), attn


class MoveVocabulary(nn.Module):
    """A discrete choice of move for each span of a clip (``noise_spans`` of them).

    A move is the nearest of ``moves`` codes (``codebook``: for each k-means cluster of training
    spans, the member span nearest its centroid; set by ``train.generator_training``) to a span's
    motion: its joints about the span's first mid hip at a few frames. The decoder's guide input
    (``z_noise`` wide) is that code, its joints at each
    frame of the span (interpolated, through a linear map), so the decoder learns to dance the
    move it is given (a learned embedding of the move index was ignored, docs/generator.md
    round 10). The prior, a GRU over spans, learns p(move | the span's music, the style, the
    previous move); generation draws the moves from it with uniform numbers, one a span, so a
    seed chooses which moves are danced, where the music leaves the choice open."""

    SAMPLES = 5   # frames of a span its motion is read at

    def __init__(self, cfg: GeneratorConfig, width: int = 64):
        super().__init__()
        self.spans, self.n = cfg.noise_spans, cfg.moves
        self.embed = nn.Embedding(cfg.moves + 1, cfg.z_noise)   # the prior's previous move; last row: none
        self.guide_proj = nn.Linear(POSE_DIM, cfg.z_noise)
        self.context = nn.Linear(2 * cfg.d_model, width)
        self.gru = nn.GRU(width + cfg.z_noise, width, batch_first=True)
        self.head = nn.Linear(width, cfg.moves)
        self.register_buffer("codebook", torch.zeros(cfg.moves, self.SAMPLES * POSE_DIM))

    def _span_edges(self, T: int) -> list[tuple[int, int]]:
        """(first, stop) frames of each span of a T-frame clip."""
        edges = torch.linspace(0, T, self.spans + 1).long().tolist()
        return list(zip(edges[:-1], edges[1:]))

    def span_motion(self, dance: torch.Tensor) -> torch.Tensor:
        """(B, T, 42) -> (B, spans, SAMPLES * 42): each span's joints about its first mid hip."""
        B, T, _ = dance.shape
        parts = []
        for a, b in self._span_edges(T):
            idx = torch.linspace(a, max(a, b - 1), self.SAMPLES).round().long()
            span = dance[:, idx].view(B, self.SAMPLES, N_JOINTS, 2)
            parts.append((span - span[:, :1, J["mid_hip"]][:, :, None]).flatten(1))
        return torch.stack(parts, 1)

    def guide(self, codes: torch.Tensor, T: int) -> torch.Tensor:
        """(B, spans) moves -> (B, T, z_noise): each frame's joints of its span's code (about the
        span's first mid hip), through the linear map."""
        B = len(codes)
        cent = self.codebook[codes].view(B, self.spans, self.SAMPLES, POSE_DIM)
        parts = []
        for s, (a, b) in enumerate(self._span_edges(T)):
            parts.append(F.interpolate(cent[:, s].transpose(1, 2), size=b - a, mode="linear",
                                       align_corners=True).transpose(1, 2))
        return self.guide_proj(torch.cat(parts, 1) * 5)   # body heights scaled to about unit size

    @staticmethod
    def body_shape(motion: torch.Tensor) -> torch.Tensor:
        """Span motion (..., SAMPLES * 42) -> the joints about each sampled frame's own mid hip."""
        joints = motion.unflatten(-1, (-1, N_JOINTS, 2))
        return joints - joints[..., J["mid_hip"]:J["mid_hip"] + 1, :]

    def codes(self, dance: torch.Tensor) -> torch.Tensor:
        """(B, T, 42) -> (B, spans) the index of each span's nearest move."""
        motion = self.span_motion(dance)
        return torch.cdist(motion, self.codebook[None].expand(len(motion), -1, -1)).argmin(-1)

    def _context(self, z_m: torch.Tensor, c_s: torch.Tensor) -> torch.Tensor:
        music = F.adaptive_avg_pool1d(z_m.transpose(1, 2), self.spans).transpose(1, 2)
        return self.context(torch.cat([music, c_s[:, None].expand(-1, self.spans, -1)], -1))

    def logits(self, z_m: torch.Tensor, c_s: torch.Tensor, codes: torch.Tensor) -> torch.Tensor:
        """Teacher-forced prior: (B, spans, moves) logits of each span's move given the ones before."""
        prev = torch.cat([codes.new_full((len(codes), 1), self.n), codes[:, :-1]], 1)
        h, _ = self.gru(torch.cat([self._context(z_m, c_s), self.embed(prev)], -1))
        return self.head(h)

    def sample(self, z_m: torch.Tensor, c_s: torch.Tensor, uniform: torch.Tensor) -> torch.Tensor:
        """(B, spans) uniform numbers in [0, 1) -> (B, spans) moves drawn from the prior in order."""
        ctx, h = self._context(z_m, c_s), None
        prev = torch.full((len(ctx),), self.n, dtype=torch.long, device=ctx.device)
        codes = []
        for s in range(self.spans):
            out, h = self.gru(torch.cat([ctx[:, s:s + 1], self.embed(prev)[:, None]], -1), h)
            cdf = self.head(out[:, 0]).softmax(-1).cumsum(-1)
            prev = torch.searchsorted(cdf, uniform[:, s:s + 1].clamp(max=1 - 1e-6) * cdf[:, -1:]).flatten()
            prev = prev.clamp(max=self.n - 1)
            codes.append(prev)
        return torch.stack(codes, 1)


class DanceDecoder(nn.Module):
    """z_m + c_s at every frame, z_init repeated and concatenated -> Bi-LSTM -> (B, T, 42)."""

    def __init__(self, cfg: GeneratorConfig):
        super().__init__()
        self.lstm = nn.LSTM(cfg.d_model + cfg.z_init + cfg.z_noise, cfg.lstm_hidden, cfg.lstm_layers, batch_first=True,
                            bidirectional=True, dropout=cfg.dropout if cfg.lstm_layers > 1 else 0.0)
        self.out = nn.Linear(2 * cfg.lstm_hidden, POSE_DIM)
        self.style_proj = None
        if cfg.style_gain > 0:
            # z_m leaves a LayerNorm (norm ~ sqrt(d)); a margin-1 c_s is ~1: scale it up to be heard.
            self.style_proj = nn.Linear(cfg.d_model, cfg.d_model)
            nn.init.orthogonal_(self.style_proj.weight, gain=cfg.style_gain)
            nn.init.zeros_(self.style_proj.bias)

    def forward(self, z_m, c_s, z_init, guide=None):
        """guide (B, T, z_noise): the move guide of every frame (``MoveVocabulary.guide``)."""
        T = z_m.shape[1]
        if self.style_proj is not None:
            c_s = self.style_proj(c_s)
        parts = [z_m + c_s[:, None, :], z_init[:, None, :].expand(-1, T, -1)]
        if guide is not None:
            parts.append(guide)
        x = torch.cat(parts, dim=-1)
        return self.out(self.lstm(x)[0])


def contrastive_loss(emb: torch.Tensor, styles: torch.Tensor, margin: float = 1.0) -> torch.Tensor:
    """Eq. 5 averaged over all pairs in the batch: Y = 0 for a pair of the same style."""
    n = emb.shape[0]
    if n < 2:
        return emb.sum() * 0
    i, j = torch.triu_indices(n, n, offset=1, device=emb.device)
    dist = (emb[i] - emb[j]).pow(2).sum(-1).add(1e-9).sqrt()
    y = (styles[i] != styles[j]).float()
    return (0.5 * (1 - y) * dist.pow(2) + 0.5 * y * F.relu(margin - dist).pow(2)).mean()


def masked_l1(pred, target, mask):
    """Mean |pred - target| over present joints; mask (B, T, 21) of 0/1."""
    m = mask.repeat_interleave(2, dim=-1)
    return ((pred - target).abs() * m).sum() / m.sum().clamp_min(1.0)


def pose_l1(pred, target, mask, root_weight: float = 1.0):
    """L1 of the dance: the joints about the mid hip, plus ``root_weight`` x the mid hip's own
    path. At 1 it is ``masked_l1`` of the joints as they are. Which way a dancer travels is
    a guess given the music (and a mirrored window travels the other way), so an L1 on the
    hip's path pulls it to the spot; below 1 the path is left more to the sign-free travel,
    spread and speed terms."""
    if root_weight == 1.0:
        return masked_l1(pred, target, mask)
    hip = J["mid_hip"]
    B, T, _ = pred.shape
    p, t = pred.view(B, T, -1, 2), target.view(B, T, -1, 2)
    rel = lambda x: x - x[:, :, hip:hip + 1]    # noqa: E731
    m = mask * mask[:, :, hip:hip + 1]          # a joint counts about the hip where both are present
    m[:, :, hip] = 0
    joints = ((rel(p) - rel(t)).abs() * m[..., None]).sum()
    root = ((p[:, :, hip] - t[:, :, hip]).abs() * mask[:, :, hip:hip + 1]).sum()
    n = 2 * (m.sum() + mask[:, :, hip].sum())
    return (joints + root_weight * root) / n.clamp_min(1.0)


def kinetic_log_l1(speed, true_speed, mask, eps: float):
    """L1 between log(eps + mean joint speed) curves (B, T-1) of two dances: joint speeds
    (B, T-1, 21), mask of joints present in both frames."""
    n = mask.sum(-1)
    k_pred = (speed * mask).sum(-1) / n.clamp_min(1.0)
    k_true = (true_speed * mask).sum(-1) / n.clamp_min(1.0)
    err = ((k_pred + eps).log() - (k_true + eps).log()).abs()
    frames = (n > 0).float()
    return (err * frames).sum() / frames.sum().clamp_min(1.0)


_FOOT_POINTS = [J[n] for n in ("r_ankle", "r_big_toe", "l_ankle", "l_big_toe")]
FEET_GROUND_BAND = 0.05     # body heights: a foot this near the floor bears weight (generator.feet.ContactRule)


def feet_l1(pred, target, vel_mask, fps: float):
    """Feet that stand on the floor, phase-free like the spread term: (1) how high the lower
    foot floats above the target's floor line (its 95th-percentile lowest point in the
    window), as a sorted distribution against the target's; (2) how fast weight-bearing feet
    (softly: near that floor) slide sideways, beyond the target's own. A regressed dance
    otherwise bobs as a whole with straight legs and both feet off the floor, and its
    standing feet skate."""
    B, T, _ = pred.shape
    p, t = pred.view(B, T, -1, 2), target.view(B, T, -1, 2)
    foot_y = lambda x: x[:, :, _FOOT_POINTS, 1].view(B, T, 2, 2).amax(-1)   # noqa: E731  (B, T, 2) lowest point, y down
    fp, ft = foot_y(p), foot_y(t)
    floor = torch.quantile(ft.amax(-1), 0.95, dim=1)[:, None]
    gap_p = (floor - fp.amax(-1)).sort(dim=1).values
    gap_t = (floor - ft.amax(-1)).sort(dim=1).values
    floating = (gap_p - gap_t).abs().mean()

    def slide(x, fy):
        near = torch.sigmoid((FEET_GROUND_BAND - (floor[..., None] - fy)) / 0.01)[:, 1:]      # (B, T-1, 2)
        ankles = x[:, :, [_FOOT_POINTS[0], _FOOT_POINTS[2]], 0]
        vx = (ankles[:, 1:] - ankles[:, :-1]).abs() * fps
        w = near * vel_mask[:, :, _FOOT_POINTS[::2]]
        return (w * vx).sum((1, 2)) / w.sum((1, 2)).clamp_min(1.0)
    skating = torch.relu(slide(p, fp) - slide(t, ft)).mean()
    return floating + skating


def spread_l1(pred, target, mask):
    """L1 between how far each joint ranges over the window (its standard deviation in time;
    the hip's own position, the other joints' relative to the hip) in the output and the target.
    Sign- and phase-free like the speed term: big key poses and wide travel pay wherever they
    fall, so the output cannot shrink to the mean pose of an uncertain choreography."""
    B, T, _ = pred.shape
    hip = J["mid_hip"]
    m = mask[..., None]

    def spread(x):
        j = x.view(B, T, -1, 2)
        rel = torch.cat([j[:, :, :hip] - j[:, :, hip:hip + 1], j[:, :, hip:hip + 1],
                         j[:, :, hip + 1:] - j[:, :, hip:hip + 1]], 2)
        n = m.sum(1).clamp_min(1.0)
        mean = (rel * m).sum(1) / n
        return (((rel - mean[:, None]) ** 2 * m).sum(1) / n + 1e-6).sqrt()   # (B, 21, 2)

    present = (mask.sum(1) > 1).float()[..., None]
    return ((spread(pred) - spread(target)).abs() * present).sum() / (2 * present.sum()).clamp_min(1.0)


def travel_l1(pred, target, mask, lag: int):
    """L1 between how far each joint gets in ``lag`` frames, |x(t + lag) - x(t)|, of two
    dances (B, T, 42); mask (B, T, 21)."""
    B, T, _ = pred.shape
    d_pred = (pred[:, lag:] - pred[:, :-lag]).view(B, T - lag, -1, 2).norm(dim=-1)
    d_true = (target[:, lag:] - target[:, :-lag]).view(B, T - lag, -1, 2).norm(dim=-1)
    m = mask[:, lag:] * mask[:, :-lag]
    return ((d_pred - d_true).abs() * m).sum() / m.sum().clamp_min(1.0)


def accel_l1(pred, target, mask):
    """L1 between each joint's acceleration magnitude |x(t+1) - 2 x(t) + x(t-1)| in two dances
    (B, T, 42), per frame; mask (B, T, 21). Sign-free like the speed term, so a hit may fall a
    frame early or late, but shaking on the spot pays for every frame it shakes."""
    B, T, _ = pred.shape
    if T < 3:
        return pred.sum() * 0
    def magnitude(x):
        return (x[:, 2:] - 2 * x[:, 1:-1] + x[:, :-2]).view(B, T - 2, -1, 2).norm(dim=-1)
    m = mask[:, 2:] * mask[:, 1:-1] * mask[:, :-2]
    return ((magnitude(pred) - magnitude(target)).abs() * m).sum() / m.sum().clamp_min(1.0)


def spectrum_log_l1(pred, target, mask, eps: float):
    """L1 between the log magnitude spectra of each joint's motion over the window, per
    coordinate: |rfft| of the frame-to-frame velocity (B, T-1, 42), eps in body heights a frame.
    Phase-free: how much each joint moves at each rate (slow travel, the bounce on the beat,
    no shake above it) pays wherever in the window it happens; per-frame terms pay only for
    the right frame, so a step of uncertain timing is cheapest left out."""
    B, T, _ = pred.shape
    if T < 4:
        return pred.sum() * 0
    m = (mask[:, 1:] * mask[:, :-1]).repeat_interleave(2, dim=-1)
    def spectrum(x):
        return torch.fft.rfft((x[:, 1:] - x[:, :-1]) * m, dim=1).abs() / math.sqrt(T - 1)
    present = (m.sum(1) > 1).float()[:, None]                     # (B, 1, 42)
    err = ((spectrum(pred) + eps).log() - (spectrum(target) + eps).log()).abs() * present
    return err.sum() / (present.sum() * (T // 2)).clamp_min(1.0)


def bone_lengths(pose: torch.Tensor) -> torch.Tensor:
    """(..., 42) poses -> (..., 20) lengths of the KINEMATIC_TREE bones."""
    p = pose.unflatten(-1, (N_JOINTS, 2))
    a = torch.tensor([e[0] for e in KINEMATIC_TREE], device=pose.device)
    b = torch.tensor([e[1] for e in KINEMATIC_TREE], device=pose.device)
    return (p[..., b, :] - p[..., a, :]).norm(dim=-1)


def forward_kinematics(root: torch.Tensor, directions: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Mid hip (B, T, 2), bone directions (B, T, 20, 2) (any length > 0), bone lengths (B, 20)
    -> (B, T, 42) joints; every bone keeps its length in every frame."""
    unit = directions / directions.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    joints = [None] * N_JOINTS
    joints[J["mid_hip"]] = root
    for k, (a, b) in enumerate(KINEMATIC_TREE):
        joints[b] = joints[a] + unit[:, :, k] * lengths[:, None, k, None]
    return torch.stack(joints, dim=2).flatten(2)


def bone_directions(pose: torch.Tensor) -> torch.Tensor:
    """(..., 42) poses -> (..., 20, 2) unit bone vectors along KINEMATIC_TREE."""
    p = pose.unflatten(-1, (N_JOINTS, 2))
    a = [e[0] for e in KINEMATIC_TREE]
    b = [e[1] for e in KINEMATIC_TREE]
    d = p[..., b, :] - p[..., a, :]
    return d / d.norm(dim=-1, keepdim=True).clamp_min(1e-6)


class DanceModel(nn.Module):
    def __init__(self, cfg: GeneratorConfig):
        super().__init__()
        self.cfg = cfg
        self.music_encoder = MusicEncoder(cfg)
        self.pose_vae = InitialPoseVAE(cfg)
        self.style_producer = StyleEmbeddingProducer(cfg)
        self.decoder = DanceDecoder(cfg)
        # last, so a file or checkpoint without it keeps its parameter order
        self.moves = None
        if cfg.moves:
            if not cfg.z_noise or cfg.noise_spans < 2:
                raise ValueError("a move vocabulary needs z_noise > 0 (its guide's width) and noise_spans > 1")
            self.moves = MoveVocabulary(cfg)
        elif cfg.z_noise:
            raise ValueError("z_noise is the width of a move vocabulary's guide: it needs moves > 0")

    def draw_noise(self, batch: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """What a generated clip's noise input is drawn from: uniforms (B, spans) that pick the
        moves of the move vocabulary."""
        return torch.rand((batch, self.cfg.noise_spans), generator=generator)

    def generate_clip(self, music: torch.Tensor, c_s: torch.Tensor, z_init: torch.Tensor,
                      lengths: torch.Tensor | None = None, noise: torch.Tensor | None = None) -> torch.Tensor:
        """(B, T, 36), (B, d), (B, z) -> poses (B, T, 42). With ``residual_init`` the Bi-LSTM
        predicts motion about the decoded initial pose, so a clip starts where it is told.
        ``lengths`` (B, 20): the bones of a kinematic model (default: the initial pose's), so
        that every clip of a long song keeps one body. ``noise``: with a move vocabulary, (B, spans)
        uniforms that draw its moves (default 0.5: near each span's median move); else unused."""
        z_m = self.music_encoder(music)
        guide = None
        if self.moves is not None:
            uniform = noise if noise is not None else z_m.new_full((len(z_m), self.cfg.noise_spans), 0.5)
            guide = self.moves.guide(self.moves.sample(z_m, c_s, uniform), z_m.shape[1])
        return self.decode(z_m, c_s, z_init, lengths, guide)

    def decode(self, z_m, c_s, z_init, lengths=None, guide=None) -> torch.Tensor:
        """Poses (B, T, 42) from the music encoding, style embedding, initial-pose latent and (with
        a move vocabulary) the move guide (B, T, z_noise)."""
        out = self.decoder(z_m, c_s, z_init, guide)
        if not self.cfg.kinematic:
            if self.cfg.residual_init:
                out = out + self.pose_vae.decode(z_init)[:, None, :]
            return out
        # Kinematic output: 2 numbers of mid-hip offset, then 20 bone-direction offsets, about
        # the decoded initial pose; its bone lengths hold for the whole clip.
        init = self.pose_vae.decode(z_init)
        hip = init.unflatten(-1, (N_JOINTS, 2))[:, J["mid_hip"]]
        root = hip[:, None, :] + out[..., :2]
        B, T = out.shape[:2]
        directions = bone_directions(init)[:, None] + out[..., 2:].reshape(B, T, len(KINEMATIC_TREE), 2)
        return forward_kinematics(root, directions, bone_lengths(init) if lengths is None else lengths)

    def _free_terms(self, pred, dance, mask) -> dict:
        """The terms that hold for any dance of this music, not only the target: the whole body's
        log speed, and the phase- and sign-free travel, spread and spectrum (unweighted)."""
        cfg, (B, T, _) = self.cfg, pred.shape
        vel_mask = mask[:, 1:] * mask[:, :-1]
        speed = (pred[:, 1:] - pred[:, :-1]).view(B, T - 1, -1, 2).norm(dim=-1)
        true_speed = (dance[:, 1:] - dance[:, :-1]).view(B, T - 1, -1, 2).norm(dim=-1)
        travel = sum(travel_l1(pred, dance, mask, k) for k in cfg.travel_lags if k < T) / max(1, len(cfg.travel_lags))
        # spectrum eps: half the kinetic term's "stopped" speed, so a still joint's spectrum is not all noise
        return {"kinetic": kinetic_log_l1(speed, true_speed, vel_mask, cfg.kinetic_eps), "travel": travel,
                "spread": spread_l1(pred, dance, mask),
                "feet": feet_l1(pred, dance, vel_mask, cfg.fps) if cfg.lambda_feet > 0 else pred.new_zeros(()),
                "spectrum": spectrum_log_l1(pred, dance, mask, cfg.kinetic_eps / 2)}

    def _weighted(self, terms: dict) -> torch.Tensor:
        cfg = self.cfg
        return (cfg.lambda_kinetic * terms["kinetic"] + cfg.lambda_travel * terms["travel"]
                + cfg.lambda_spread * terms["spread"] + cfg.lambda_spectrum * terms["spectrum"]
                + cfg.lambda_feet * terms["feet"])

    def forward(self, music, dance, mask, reference, style_ids=None, contrastive: bool = True) -> dict:
        """Training losses (Eq. 6). music (B,T,36), dance (B,T,42) target, mask (B,T,21),
        reference (B,T_r,42) clips of the same style as each target, style_ids (B,)."""
        cfg = self.cfg
        c_s, attn = self.style_producer(reference)
        # The VAE learns on the first pose (what starts a clip) and on one random pose per clip.
        B, T, _ = dance.shape
        rand_t = torch.randint(0, T, (B,), device=dance.device)
        poses = torch.cat([dance[:, 0], dance[torch.arange(B), rand_t]], 0)
        rcon_init, kl_init, z = self.pose_vae.losses(poses)
        z_init = z[:B]
        z_m = self.music_encoder(music)
        extra = {}
        if self.moves is not None:
            # The decoder dances the target's own moves; the prior learns to choose them, and
            # "pred_prior" (moves drawn from it, what generation does) is left for the critics.
            codes = self.moves.codes(dance)
            pred = self.decode(z_m, c_s, z_init, guide=self.moves.guide(codes, T))
            logits = self.moves.logits(z_m, c_s, codes)
            extra["moves"] = F.cross_entropy(logits.flatten(0, 1), codes.flatten())
            with torch.no_grad():
                drawn = self.moves.sample(z_m, c_s, torch.rand(codes.shape, device=dance.device))
            extra["pred_prior"] = self.decode(z_m, c_s, z_init, guide=self.moves.guide(drawn, T))
            # The body's shape about each frame's own mid hip: the travel is left to the travel terms
            # (the guide shows the hip's path; the shape alone is what a move must hold).
            follow = self.moves.body_shape(self.moves.span_motion(extra["pred_prior"])) - self.moves.body_shape(self.moves.codebook[drawn])
            extra["follow"] = follow.abs().mean()
        else:
            pred = self.decode(z_m, c_s, z_init)
        rcon = pose_l1(pred, dance, mask, cfg.lambda_root)
        vel_mask = mask[:, 1:] * mask[:, :-1]
        vel = masked_l1(pred[:, 1:] - pred[:, :-1], dance[:, 1:] - dance[:, :-1], vel_mask) * cfg.fps / 10
        total = rcon + cfg.lambda_rcon_init * rcon_init + cfg.lambda_kl_init * kl_init
        total = total + cfg.lambda_velocity * vel
        speed = (pred[:, 1:] - pred[:, :-1]).view(B, T - 1, -1, 2).norm(dim=-1)
        true_speed = (dance[:, 1:] - dance[:, :-1]).view(B, T - 1, -1, 2).norm(dim=-1)
        speed_l1 = ((speed - true_speed).abs() * vel_mask).sum() / vel_mask.sum().clamp_min(1.0) * cfg.fps / 10
        total = total + cfg.lambda_speed * speed_l1
        free = self._free_terms(pred, dance, mask)
        total = total + self._weighted(free)
        accel = accel_l1(pred, dance, mask) * cfg.fps ** 2 / 100
        total = total + cfg.lambda_accel * accel
        if "moves" in extra:
            total = total + cfg.lambda_moves * extra["moves"] + cfg.lambda_follow * extra["follow"]
        if "pred_prior" in extra and cfg.lambda_prior > 0:
            extra["prior"] = self._weighted(self._free_terms(extra["pred_prior"], dance, mask))
            total = total + cfg.lambda_prior * extra["prior"]
        out = {**extra, **free, "rcon": rcon, "rcon_init": rcon_init, "kl_init": kl_init, "velocity": vel,
               "speed": speed_l1, "accel": accel, "pred": pred, "c_s": c_s, "attn": attn}
        if style_ids is not None:
            style = contrastive_loss(c_s, style_ids, cfg.margin)
            out["style"] = style
            if contrastive:
                total = total + cfg.lambda_style * style
        out["loss"] = total
        return out
