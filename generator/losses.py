"""The dance model's loss terms (Eq. 1-6 and our additions): each compares a generated dance
(B, T, 42) with the target of the same music, over the joints present (mask (B, T, 21)).
``DanceModel.forward`` weighs them with the ``GeneratorConfig`` lambdas."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from generator.contract.skeleton import J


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
    rel = lambda x: x - x[:, :, hip : hip + 1]  # noqa: E731
    m = mask * mask[:, :, hip : hip + 1]  # a joint counts about the hip where both are present
    m[:, :, hip] = 0
    joints = ((rel(p) - rel(t)).abs() * m[..., None]).sum()
    root = ((p[:, :, hip] - t[:, :, hip]).abs() * mask[:, :, hip : hip + 1]).sum()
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
FEET_GROUND_BAND = 0.05  # body heights: a foot this near the floor bears weight (generator.feet.ContactRule)


def feet_l1(pred, target, vel_mask, fps: float):
    """Feet that stand on the floor, phase-free like the spread term: (1) how high the lower
    foot floats above the target's floor line (its 95th-percentile lowest point in the
    window), as a sorted distribution against the target's; (2) how fast weight-bearing feet
    (softly: near that floor) slide sideways, beyond the target's own. A regressed dance
    otherwise bobs as a whole with straight legs and both feet off the floor, and its
    standing feet skate."""
    B, T, _ = pred.shape
    p, t = pred.view(B, T, -1, 2), target.view(B, T, -1, 2)
    foot_y = lambda x: x[:, :, _FOOT_POINTS, 1].view(B, T, 2, 2).amax(-1)  # noqa: E731  (B, T, 2) lowest point, y down
    fp, ft = foot_y(p), foot_y(t)
    floor = torch.quantile(ft.amax(-1), 0.95, dim=1)[:, None]
    gap_p = (floor - fp.amax(-1)).sort(dim=1).values
    gap_t = (floor - ft.amax(-1)).sort(dim=1).values
    floating = (gap_p - gap_t).abs().mean()

    def slide(x, fy):
        near = torch.sigmoid((FEET_GROUND_BAND - (floor[..., None] - fy)) / 0.01)[:, 1:]  # (B, T-1, 2)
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
        rel = torch.cat(
            [
                j[:, :, :hip] - j[:, :, hip : hip + 1],
                j[:, :, hip : hip + 1],
                j[:, :, hip + 1 :] - j[:, :, hip : hip + 1],
            ],
            2,
        )
        n = m.sum(1).clamp_min(1.0)
        mean = (rel * m).sum(1) / n
        return (((rel - mean[:, None]) ** 2 * m).sum(1) / n + 1e-6).sqrt()  # (B, 21, 2)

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

    present = (m.sum(1) > 1).float()[:, None]  # (B, 1, 42)
    err = ((spectrum(pred) + eps).log() - (spectrum(target) + eps).log()).abs() * present
    return err.sum() / (present.sum() * (T // 2)).clamp_min(1.0)
