"""An independent style judge for the evaluation: embeddings (FID columns) and a classifier
(style accuracy), trained on ground-truth dances only, never on a generator's output.

A small 1D-conv net over windows of body-centred motion (positions relative to the window's
mean hip, plus velocities), mean+std pooled over time into a ``dim``-d embedding, and a
linear classifier on top, trained with cross-entropy. It shares nothing with the generator
being judged (the paper's own style encoder is part of its model, so it cannot judge it).
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import nn

from generator.contract.constants import FPS
from train.evaluation.metrics import normalized_keypoints
from generator.contract.skeleton import J, N_JOINTS
from generator.contract.weights import load_into, load_weights, save_weights

KIND = "style-judge"


@dataclass
class StyleJudgeConfig:
    styles: list = field(default_factory=list)
    window: int = 120  # frames (4 s at 30 fps)
    hop: int = 60  # between windows when embedding a whole dance
    channels: int = 64
    dim: int = 32
    steps: int = 400
    batch: int = 64
    lr: float = 3e-3
    seed: int = 0


def motion_windows(poses, window: int, hop: int, fps: float = FPS) -> np.ndarray:
    """(N, 4*21, window) float32: per window, positions minus the window's mean hip and
    velocities (heights/s), channels first. A dance shorter than a window is edge-padded."""
    if hasattr(poses, "fps") and abs(poses.fps - fps) > 1e-6:
        poses = poses.resample(fps)
    kp = normalized_keypoints(poses)
    if len(kp) < window:
        kp = np.concatenate([kp, kp[-1:].repeat(window - len(kp), 0)])
    starts = list(range(0, len(kp) - window + 1, hop)) or [0]
    out = []
    for s in starts:
        w = kp[s : s + window]
        pos = w - w[:, J["mid_hip"]].mean(0)
        vel = np.gradient(w, axis=0) * fps / 4.0  # about the positions' scale
        out.append(np.concatenate([pos.reshape(window, -1), vel.reshape(window, -1)], 1).T)
    return np.stack(out).astype(np.float32)


class StyleJudgeNet(nn.Module):
    def __init__(self, cfg: StyleJudgeConfig):
        super().__init__()
        c = cfg.channels
        self.cfg = cfg
        self.conv = nn.Sequential(
            nn.Conv1d(4 * N_JOINTS, c, 5, padding=2),
            nn.GELU(),
            nn.Conv1d(c, c, 5, stride=2, padding=2),
            nn.GELU(),
            nn.Conv1d(c, c, 5, stride=2, padding=2),
            nn.GELU(),
        )
        self.embed = nn.Linear(2 * c, cfg.dim)
        self.classify = nn.Linear(cfg.dim, max(1, len(cfg.styles)))

    def embedding(self, x: torch.Tensor) -> torch.Tensor:
        h = self.conv(x)
        return self.embed(torch.cat([h.mean(-1), h.std(-1)], 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.classify(torch.relu(self.embedding(x)))


class StyleJudge:
    def __init__(self, net: StyleJudgeNet):
        self.net = net.eval()
        self.cfg = net.cfg

    @property
    def styles(self) -> list[str]:
        return list(self.cfg.styles)

    @classmethod
    def fit(cls, dances: list, styles: list[str], config: StyleJudgeConfig | None = None, log=None) -> "StyleJudge":
        """Train on ground-truth dances (PoseSequences or (T,21,2) arrays) with their style names."""
        cfg = config or StyleJudgeConfig()
        cfg.styles = sorted(set(styles))
        torch.manual_seed(cfg.seed)
        rng = np.random.default_rng(cfg.seed)
        windows, labels = [], []
        for d, s in zip(dances, styles):
            w = motion_windows(d, cfg.window, max(1, cfg.window // 8))
            windows.append(w)
            labels += [cfg.styles.index(s)] * len(w)
        x = torch.from_numpy(np.concatenate(windows))
        y = torch.as_tensor(labels)
        net = StyleJudgeNet(cfg)
        opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=1e-3)
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, cfg.lr, total_steps=cfg.steps)
        net.train()
        for step in range(cfg.steps):
            idx = torch.from_numpy(rng.integers(0, len(x), cfg.batch))
            loss = nn.functional.cross_entropy(net(x[idx]), y[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            if log is not None and (step % 100 == 0 or step == cfg.steps - 1):
                log(f"style judge step {step}: loss {loss.item():.3f}")
        return cls(net)

    @torch.inference_mode()
    def window_embeddings(self, poses) -> np.ndarray:
        """(N, dim) embeddings of a dance's windows."""
        x = torch.from_numpy(motion_windows(poses, self.cfg.window, self.cfg.hop))
        return self.net.embedding(x).numpy().astype(np.float64)

    @torch.inference_mode()
    def predict(self, poses) -> str:
        """The style whose mean log-probability over the dance's windows is highest."""
        x = torch.from_numpy(motion_windows(poses, self.cfg.window, self.cfg.hop))
        logp = torch.log_softmax(self.net(x), -1).mean(0)
        return self.cfg.styles[int(logp.argmax())]

    def save(self, path: str | os.PathLike) -> None:
        save_weights(path, self.net.state_dict(), KIND, asdict(self.cfg))

    @classmethod
    def load(cls, path: str | os.PathLike) -> "StyleJudge":
        tensors, config, _ = load_weights(path, KIND)
        net = StyleJudgeNet(StyleJudgeConfig(**config))
        load_into(net, tensors, path)
        return cls(net)
