"""The paper's music-to-dance model (sections 4.1-4.3): a transformer music encoder, an
initial-pose VAE, a style embedding producer (2-D convs + GRU over motion differences,
attention over a learnable style memory) and a Bi-LSTM dance decoder; ``DanceModel.forward``
is the training step's loss (Eq. 6). Poses are body-centred normalized units
(``generator.contract.skeleton.normalize``), flattened to 42 numbers a frame (x0, y0, x1, y1, ...).

The config is ``generator.config``, the loss terms ``generator.losses``, the bones
``generator.kinematics``; their names are imported here too, where callers have found them."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from generator.config import GeneratorConfig
from generator.contract.skeleton import J, N_JOINTS
from generator.kinematics import (
    KINEMATIC_TREE,
    POSE_DIM,
    bone_directions,
    bone_lengths,  # noqa: F401
    forward_kinematics,
)
from generator.losses import (
    accel_l1,
    contrastive_loss,
    feet_l1,
    kinetic_log_l1,
    masked_l1,  # noqa: F401
    pose_l1,
    spectrum_log_l1,
    spread_l1,
    travel_l1,
)

__all__ = [
    "GeneratorConfig",
    "DanceModel",
    "MusicEncoder",
    "InitialPoseVAE",
    "StyleEmbeddingProducer",
    "MoveVocabulary",
    "DanceDecoder",
    "POSE_DIM",
    "KINEMATIC_TREE",
    "bone_directions",
    "bone_lengths",
    "forward_kinematics",
    "accel_l1",
    "contrastive_loss",
    "feet_l1",
    "kinetic_log_l1",
    "masked_l1",
    "pose_l1",
    "spectrum_log_l1",
    "spread_l1",
    "travel_l1",
]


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
        layer = nn.TransformerEncoderLayer(
            cfg.d_model, cfg.n_heads, cfg.d_ff, cfg.dropout, batch_first=True, norm_first=True
        )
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
        self.encoder = nn.Sequential(nn.Linear(POSE_DIM, h), nn.SiLU(), nn.Linear(h, h), nn.SiLU(), nn.Linear(h, 2 * z))
        self.decoder = nn.Sequential(nn.Linear(z, h), nn.SiLU(), nn.Linear(h, h), nn.SiLU(), nn.Linear(h, POSE_DIM))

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
        diff = (clip[:, 1:] - clip[:, :-1]).abs() * self.motion_scale  # (B, T-1, 42)
        B, T1, _ = diff.shape
        x = diff.view(B, T1, N_JOINTS, 2).permute(0, 3, 1, 2)  # (B, 2, T-1, 21)
        x = self.convs(x)  # (B, C, T', 21)
        x = x.permute(0, 2, 1, 3).flatten(2)  # (B, T', C*21)
        _, h = self.gru(x)
        return h[-1]

    def attention(self, z_motion: torch.Tensor) -> torch.Tensor:
        """Prototype weights (B, d_w), heads averaged; each row sums to 1."""
        B, d = z_motion.shape
        dh = d // self.heads
        q = self.q(z_motion).view(B, self.heads, 1, dh)
        k = self.k(self.memory).view(-1, self.heads, dh).transpose(0, 1)  # (h, d_w, dh)
        logits = (q @ k.transpose(-1, -2)).squeeze(2) / math.sqrt(dh)  # (B, h, d_w)
        return logits.softmax(-1).mean(1)

    def embed_weights(self, attn: torch.Tensor) -> torch.Tensor:
        return attn @ self.memory

    def forward(self, clip: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        attn = self.attention(self.motion(clip))
        return self.embed_weights(attn), attn


class MoveVocabulary(nn.Module):
    """A discrete choice of move for each span of a clip (``noise_spans`` of them).

    A move is the nearest of ``moves`` codes (``codebook``: for each k-means cluster of training
    spans, the member span nearest its centroid; set by ``train.generator_training.trainer``) to a span's
    motion: its joints about the span's first mid hip at a few frames. The decoder's guide input
    (``z_noise`` wide) is that code, its joints at each
    frame of the span (interpolated, through a linear map), so the decoder learns to dance the
    move it is given (a learned embedding of the move index was ignored, docs/generator.md
    round 10). The prior, a GRU over spans, learns p(move | the span's music, the style, the
    previous move); generation draws the moves from it with uniform numbers, one a span, so a
    seed chooses which moves are danced, where the music leaves the choice open."""

    SAMPLES = 5  # frames of a span its motion is read at

    def __init__(self, cfg: GeneratorConfig, width: int = 64):
        super().__init__()
        self.spans, self.n = cfg.noise_spans, cfg.moves
        self.embed = nn.Embedding(cfg.moves + 1, cfg.z_noise)  # the prior's previous move; last row: none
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
            parts.append(
                F.interpolate(cent[:, s].transpose(1, 2), size=b - a, mode="linear", align_corners=True).transpose(1, 2)
            )
        return self.guide_proj(torch.cat(parts, 1) * 5)  # body heights scaled to about unit size

    @staticmethod
    def body_shape(motion: torch.Tensor) -> torch.Tensor:
        """Span motion (..., SAMPLES * 42) -> the joints about each sampled frame's own mid hip."""
        joints = motion.unflatten(-1, (-1, N_JOINTS, 2))
        return joints - joints[..., J["mid_hip"] : J["mid_hip"] + 1, :]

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
            out, h = self.gru(torch.cat([ctx[:, s : s + 1], self.embed(prev)[:, None]], -1), h)
            cdf = self.head(out[:, 0]).softmax(-1).cumsum(-1)
            prev = torch.searchsorted(cdf, uniform[:, s : s + 1].clamp(max=1 - 1e-6) * cdf[:, -1:]).flatten()
            prev = prev.clamp(max=self.n - 1)
            codes.append(prev)
        return torch.stack(codes, 1)


class DanceDecoder(nn.Module):
    """z_m + c_s at every frame, z_init repeated and concatenated -> Bi-LSTM -> (B, T, 42)."""

    def __init__(self, cfg: GeneratorConfig):
        super().__init__()
        self.lstm = nn.LSTM(
            cfg.d_model + cfg.z_init + cfg.z_noise,
            cfg.lstm_hidden,
            cfg.lstm_layers,
            batch_first=True,
            bidirectional=True,
            dropout=cfg.dropout if cfg.lstm_layers > 1 else 0.0,
        )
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

    def generate_clip(
        self,
        music: torch.Tensor,
        c_s: torch.Tensor,
        z_init: torch.Tensor,
        lengths: torch.Tensor | None = None,
        noise: torch.Tensor | None = None,
    ) -> torch.Tensor:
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
        return {
            "kinetic": kinetic_log_l1(speed, true_speed, vel_mask, cfg.kinetic_eps),
            "travel": travel,
            "spread": spread_l1(pred, dance, mask),
            "feet": feet_l1(pred, dance, vel_mask, cfg.fps) if cfg.lambda_feet > 0 else pred.new_zeros(()),
            "spectrum": spectrum_log_l1(pred, dance, mask, cfg.kinetic_eps / 2),
        }

    def _weighted(self, terms: dict) -> torch.Tensor:
        cfg = self.cfg
        return (
            cfg.lambda_kinetic * terms["kinetic"]
            + cfg.lambda_travel * terms["travel"]
            + cfg.lambda_spread * terms["spread"]
            + cfg.lambda_spectrum * terms["spectrum"]
            + cfg.lambda_feet * terms["feet"]
        )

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
            follow = self.moves.body_shape(self.moves.span_motion(extra["pred_prior"])) - self.moves.body_shape(
                self.moves.codebook[drawn]
            )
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
        accel = accel_l1(pred, dance, mask) * cfg.fps**2 / 100
        total = total + cfg.lambda_accel * accel
        if "moves" in extra:
            total = total + cfg.lambda_moves * extra["moves"] + cfg.lambda_follow * extra["follow"]
        if "pred_prior" in extra and cfg.lambda_prior > 0:
            extra["prior"] = self._weighted(self._free_terms(extra["pred_prior"], dance, mask))
            total = total + cfg.lambda_prior * extra["prior"]
        out = {
            **extra,
            **free,
            "rcon": rcon,
            "rcon_init": rcon_init,
            "kl_init": kl_init,
            "velocity": vel,
            "speed": speed_l1,
            "accel": accel,
            "pred": pred,
            "c_s": c_s,
            "attn": attn,
        }
        if style_ids is not None:
            style = contrastive_loss(c_s, style_ids, cfg.margin)
            out["style"] = style
            if contrastive:
                total = total + cfg.lambda_style * style
        out["loss"] = total
        return out
