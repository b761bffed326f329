"""Baselines of the paper's Table 1, trained on the same pairs with the same step budget.

Every baseline maps raw (T, 36) music features, a style name, a seed and an optional
initial pose to (T, 21, 2) body-centred poses (``generator.contract.skeleton.normalize`` units).

* ``LSTMBaseline`` — Shlizerman et al. 2018 ("Audio to body dynamics"): one LSTM reads the
  music and regresses the pose of each frame with a short time delay (the net sees
  ``delay`` frames of future audio). A style one-hot is appended to its input so it can be
  asked for a style at all (the original has one style per model). Deterministic: it
  ignores the seed and the initial pose.
* ``MelodyNet`` — Tang et al. 2018 ("Dance with melody"): an LSTM autoencoder reduces the
  acoustic features to a small code; a beat mask holds that code between beats (the
  encoder's hidden code is only let through on beat frames, with the beat phase as a
  temporal index), and an autoregressive motion LSTM turns the masked code plus the
  previous pose into the next pose (absolute, so errors do not integrate). Trained with
  teacher forcing on noisy previous poses.
* ``RuleBaseline`` — the synthetic world's rule-based choreographer
  (``train.data.synthetic.choreography.choreograph``), a retrieval-like baseline that needs no
  training; it only knows the synthetic world's styles.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

from generator.contract.constants import BEAT, N_FEATURES
from train.evaluation.metrics import normalized_keypoints
from generator.music import FeatureStats
from generator.contract.skeleton import N_JOINTS
from generator.contract.weights import load_into, load_weights, save_weights
from train.data.synthetic.choreography import choreograph

POSE = 2 * N_JOINTS


@dataclass
class Pair:
    """One training/evaluation pair: raw music features and the real dance, body-centred."""

    song: str
    style: str
    features: np.ndarray  # (T, 36)
    keypoints: np.ndarray  # (T, 21, 2) normalized


def make_pair(song: str, style: str, features: np.ndarray, dance) -> Pair:
    kp = normalized_keypoints(dance)
    n = min(len(kp), len(features))
    return Pair(song, style, np.asarray(features[:n], np.float32), kp[:n].astype(np.float32))


@dataclass
class TrainBudget:
    steps: int = 600
    batch: int = 32
    window: int = 120
    lr: float = 2e-3
    seed: int = 0


def _batches(pairs: list[Pair], stats: FeatureStats, styles: list[str], budget: TrainBudget):
    """Endless random (features, style one-hot, poses) crops; order fixed by the seed."""
    rng = np.random.default_rng(budget.seed)
    feats = [stats.apply(p.features) for p in pairs]
    eye = np.eye(len(styles), dtype=np.float32)
    while True:
        f, s, k = [], [], []
        for i in rng.integers(0, len(pairs), budget.batch):
            T = len(pairs[i].keypoints)
            W = min(budget.window, T)
            a = int(rng.integers(0, T - W + 1))
            f.append(np.pad(feats[i][a : a + W], ((0, budget.window - W), (0, 0)), mode="edge"))
            k.append(
                np.pad(pairs[i].keypoints[a : a + W].reshape(W, POSE), ((0, budget.window - W), (0, 0)), mode="edge")
            )
            s.append(eye[styles.index(pairs[i].style)])
        yield (torch.from_numpy(np.stack(f)), torch.from_numpy(np.stack(s)), torch.from_numpy(np.stack(k)))


def _train(model: nn.Module, loss_fn, pairs, stats, styles, budget: TrainBudget, log=None) -> list[float]:
    torch.manual_seed(budget.seed)
    opt = torch.optim.Adam(model.parameters(), lr=budget.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, budget.steps)
    losses = []
    model.train()
    for step, (f, s, k) in zip(range(budget.steps), _batches(pairs, stats, styles, budget)):
        loss = loss_fn(f, s, k)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        losses.append(loss.item())
        if log is not None and (step % 100 == 0 or step == budget.steps - 1):
            log(f"{type(model).__name__} step {step}: loss {loss.item():.4f}")
    model.eval()
    return losses


def _style_onehot(styles: list[str], style: str, T: int) -> torch.Tensor:
    v = torch.zeros(1, T, len(styles))
    v[..., styles.index(style)] = 1
    return v


def _save(path, kind: str, net: nn.Module, cfg, stats: FeatureStats, styles: list[str], extra=None) -> None:
    tensors = dict(net.state_dict())
    tensors.update(stats.to_tensors())
    for k, v in (extra or {}).items():
        tensors[k] = torch.as_tensor(v)
    save_weights(path, tensors, kind, {"model": asdict(cfg), "styles": list(styles)})


def _load(path, kind: str, cfg_cls, net_cls):
    tensors, config, _ = load_weights(path, kind)
    cfg, styles = cfg_cls(**config["model"]), list(config["styles"])
    net = net_cls(cfg, len(styles))
    own = set(net.state_dict())
    load_into(net, {k: v for k, v in tensors.items() if k in own}, path)
    return net, FeatureStats.from_tensors(tensors), styles, tensors


# --- Shlizerman et al. 2018 ------------------------------------------------------------


@dataclass
class LSTMConfig:
    hidden: int = 200
    layers: int = 1
    delay: int = 6  # frames of future audio seen (the paper's time delay)


class LSTMNet(nn.Module):
    def __init__(self, cfg: LSTMConfig, n_styles: int):
        super().__init__()
        self.cfg = cfg
        self.lstm = nn.LSTM(N_FEATURES + n_styles, cfg.hidden, cfg.layers, batch_first=True)
        self.out = nn.Linear(cfg.hidden, POSE)

    def forward(self, feats: torch.Tensor, style: torch.Tensor) -> torch.Tensor:
        d = self.cfg.delay
        # shift the audio d frames earlier: output t sees audio up to t + d
        shifted = torch.cat([feats[:, d:], feats[:, -1:].expand(-1, d, -1)], 1) if d else feats
        h, _ = self.lstm(torch.cat([shifted, style.expand(-1, feats.shape[1], -1)], -1))
        return self.out(h)


class LSTMBaseline:
    name = "LSTM"

    def __init__(self, net: LSTMNet, stats: FeatureStats, styles: list[str]):
        self.net, self.stats, self.styles = net, stats, list(styles)

    @classmethod
    def fit(
        cls, pairs: list[Pair], styles: list[str], budget: TrainBudget, cfg: LSTMConfig | None = None, log=None
    ) -> "LSTMBaseline":
        stats = FeatureStats.fit([p.features for p in pairs])
        torch.manual_seed(budget.seed)
        net = LSTMNet(cfg or LSTMConfig(), len(styles))
        mse = nn.functional.mse_loss
        self = cls(net, stats, styles)
        self.losses = _train(net, lambda f, s, k: mse(net(f, s[:, None]), k), pairs, stats, styles, budget, log)
        return self

    KIND = "baseline-lstm"

    def save(self, path) -> None:
        _save(path, self.KIND, self.net, self.net.cfg, self.stats, self.styles)

    @classmethod
    def load(cls, path) -> "LSTMBaseline":
        net, stats, styles, _ = _load(path, cls.KIND, LSTMConfig, LSTMNet)
        return cls(net.eval(), stats, styles)

    @torch.inference_mode()
    def generate(self, features: np.ndarray, style: str, seed: int = 0, init_pose=None) -> np.ndarray:
        f = torch.from_numpy(self.stats.apply(features))[None]
        out = self.net(f, _style_onehot(self.styles, style, 1))[0].numpy()
        return out.reshape(-1, N_JOINTS, 2)


# --- MelodyNet (Tang et al. 2018) ------------------------------------------------------


@dataclass
class MelodyNetConfig:
    code: int = 16  # reduced acoustic features
    audio_hidden: int = 64
    motion_hidden: int = 192
    teacher_noise: float = 0.05  # body heights of noise on the teacher-forced previous pose
    recon_weight: float = 0.5


def beat_masked(code: torch.Tensor, beat: torch.Tensor) -> torch.Tensor:
    """Hold the code of the latest beat frame (mask = beat flag); frames before the first
    beat see the first frame's code."""
    B, T, _ = code.shape
    idx = torch.where(beat > 0.5, torch.arange(T).expand(B, T), torch.zeros(B, T, dtype=torch.long))
    idx = torch.cummax(idx, dim=1).values
    return torch.gather(code, 1, idx[..., None].expand(-1, -1, code.shape[-1]))


def beat_phase(beat: torch.Tensor) -> torch.Tensor:
    """(B, T, 2) sin/cos of the position between beats (0 at a beat, 1 at the next)."""
    B, T = beat.shape
    t = torch.arange(T).expand(B, T)
    last = torch.cummax(torch.where(beat > 0.5, t, torch.zeros_like(t)), 1).values
    gaps = []
    for b in range(B):
        where = torch.nonzero(beat[b] > 0.5).flatten()
        gaps.append(float(torch.diff(where).float().median()) if len(where) > 1 else 15.0)
    period = torch.tensor(gaps)[:, None].clamp(min=4)
    ph = ((t - last) / period).clamp(0, 1) * 2 * np.pi
    return torch.stack([torch.sin(ph), torch.cos(ph)], -1)


class MelodyNetModel(nn.Module):
    def __init__(self, cfg: MelodyNetConfig, n_styles: int):
        super().__init__()
        self.cfg = cfg
        self.enc = nn.LSTM(N_FEATURES, cfg.audio_hidden, batch_first=True)
        self.to_code = nn.Linear(cfg.audio_hidden, cfg.code)
        self.dec = nn.LSTM(cfg.code, cfg.audio_hidden, batch_first=True)
        self.to_feats = nn.Linear(cfg.audio_hidden, N_FEATURES)
        self.motion = nn.LSTM(cfg.code + 2 + n_styles + POSE, cfg.motion_hidden, batch_first=True)
        self.to_pose = nn.Linear(cfg.motion_hidden, POSE)

    def condition(self, feats: torch.Tensor, style: torch.Tensor):
        code = torch.tanh(self.to_code(self.enc(feats)[0]))
        beat = feats[..., BEAT]
        cond = torch.cat([beat_masked(code, beat), beat_phase(beat), style.expand(-1, feats.shape[1], -1)], -1)
        return code, cond

    def losses(self, feats, style, poses) -> torch.Tensor:
        code, cond = self.condition(feats, style[:, None])
        recon = self.to_feats(self.dec(code)[0])
        prev = torch.cat([poses[:, :1], poses[:, :-1]], 1)
        prev = prev + self.cfg.teacher_noise * torch.randn_like(prev)
        pred = self.to_pose(self.motion(torch.cat([cond, prev], -1))[0])
        return nn.functional.mse_loss(pred, poses) * 100 + self.cfg.recon_weight * nn.functional.mse_loss(recon, feats)

    @torch.inference_mode()
    def rollout(self, feats, style, first_pose: torch.Tensor) -> torch.Tensor:
        _, cond = self.condition(feats, style[:, None])
        pose, state, out = first_pose, None, []
        for t in range(feats.shape[1]):
            h, state = self.motion(torch.cat([cond[:, t : t + 1], pose[:, None]], -1), state)
            pose = self.to_pose(h[:, 0])
            out.append(pose)
        return torch.stack(out, 1)


class MelodyNet:
    name = "MelodyNet"

    def __init__(self, model: MelodyNetModel, stats: FeatureStats, styles: list[str], start_poses: dict):
        self.model, self.stats, self.styles, self.start_poses = model, stats, list(styles), start_poses

    @classmethod
    def fit(
        cls, pairs: list[Pair], styles: list[str], budget: TrainBudget, cfg: MelodyNetConfig | None = None, log=None
    ) -> "MelodyNet":
        stats = FeatureStats.fit([p.features for p in pairs])
        torch.manual_seed(budget.seed)
        model = MelodyNetModel(cfg or MelodyNetConfig(), len(styles))
        starts = {s: np.stack([p.keypoints[0] for p in pairs if p.style == s]) for s in styles}
        self = cls(model, stats, styles, starts)
        self.losses = _train(model, model.losses, pairs, stats, styles, budget, log)
        return self

    KIND = "baseline-melodynet"

    def save(self, path) -> None:
        starts = {f"start_poses.{s}": v for s, v in self.start_poses.items()}
        _save(path, self.KIND, self.model, self.model.cfg, self.stats, self.styles, starts)

    @classmethod
    def load(cls, path) -> "MelodyNet":
        model, stats, styles, tensors = _load(path, cls.KIND, MelodyNetConfig, MelodyNetModel)
        starts = {s: tensors[f"start_poses.{s}"].numpy() for s in styles}
        return cls(model.eval(), stats, styles, starts)

    def generate(self, features: np.ndarray, style: str, seed: int = 0, init_pose=None) -> np.ndarray:
        if init_pose is None:  # a training dance's first pose of that style, chosen by the seed
            pool = self.start_poses[style]
            init_pose = pool[np.random.default_rng(seed).integers(len(pool))]
        f = torch.from_numpy(self.stats.apply(features))[None]
        first = torch.from_numpy(np.asarray(init_pose, np.float32).reshape(1, POSE))
        out = self.model.rollout(f, _style_onehot(self.styles, style, 1)[:, 0], first)[0].numpy()
        return out.reshape(-1, N_JOINTS, 2)


# --- the synthetic world's choreographer ----------------------------------------------


class RuleBaseline:
    name = "Rule-based"

    def __init__(self, styles: list[str]):
        self.styles = list(styles)

    def generate(self, features: np.ndarray, style: str, seed: int = 0, init_pose=None) -> np.ndarray:
        seq = choreograph(features, style, seed)
        return normalized_keypoints(seq)[: len(features)]
