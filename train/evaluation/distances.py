"""Distances between sets of features, as the paper's Table 1 and Bailando report them: the
Fréchet distance of Gaussians fitted to two sets (FID; style-consistency FID over style
embeddings, FID_k over kinetic features), diversity (Div_k, and the paper's diversity FID over
initial poses) and style accuracy. Plain numpy on (N, D) arrays: the features themselves
(``train.evaluation.metrics.kinetic_features_2d``, the style judge's embeddings) come from
elsewhere."""

from __future__ import annotations

import numpy as np


def frechet_from_stats(mu1, cov1, mu2, cov2) -> float:
    """||mu1 - mu2||^2 + tr(S1 + S2 - 2 (S1 S2)^(1/2)): the Fréchet (2-Wasserstein) distance
    between two Gaussians, as FID computes it."""
    mu1, mu2 = np.atleast_1d(mu1).astype(np.float64), np.atleast_1d(mu2).astype(np.float64)
    cov1, cov2 = np.atleast_2d(cov1).astype(np.float64), np.atleast_2d(cov2).astype(np.float64)
    # tr (S1 S2)^(1/2) = tr (S1^(1/2) S2 S1^(1/2))^(1/2): symmetric, stable for singular S
    root1 = _psd_sqrt(cov1)
    inner = np.linalg.eigvalsh(root1 @ cov2 @ root1)
    tr_covmean = np.sqrt(np.clip(inner, 0, None)).sum()
    value = float(((mu1 - mu2) ** 2).sum() + np.trace(cov1) + np.trace(cov2) - 2 * tr_covmean)
    return max(value, 0.0)


def _psd_sqrt(cov: np.ndarray) -> np.ndarray:
    w, v = np.linalg.eigh((cov + cov.T) / 2)
    return (v * np.sqrt(np.clip(w, 0, None))) @ v.T


def gaussian_stats(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x = np.asarray(x, np.float64)
    if x.ndim != 2 or len(x) < 2:
        raise ValueError(f"need an (N >= 2, D) set of embeddings, got shape {x.shape}")
    return x.mean(0), np.cov(x, rowvar=False)


def frechet_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Fréchet distance between Gaussians fitted to two (N, D) embedding sets. Used as the
    paper's style-consistency FID (style embeddings of generated vs real dances of a style)."""
    return frechet_from_stats(*gaussian_stats(a), *gaussian_stats(b))


def diversity_fid(groups: list[np.ndarray]) -> float:
    """Diversity for the same music under many initial poses: for each song's (K, D) set of
    style embeddings, the Fréchet distance between its Gaussian and the point mass at its
    mean (= tr(cov) = half the mean squared pairwise distance); averaged over songs.
    The paper calls its diversity score an FID between generated style embeddings without
    naming the second set; this reading is 0 for a generator that ignores the initial pose
    and grows with the spread, so higher = more diverse, as in its Table 1."""
    vals = []
    for g in groups:
        g = np.asarray(g, np.float64)
        if len(g) >= 2:
            mu, cov = gaussian_stats(g)
            vals.append(frechet_from_stats(mu, cov, mu, np.zeros_like(cov)))
    return float(np.mean(vals)) if vals else float("nan")


def normalize_by(reference: np.ndarray, *others: np.ndarray) -> list[np.ndarray]:
    """Standardise every set with the reference set's mean and std (Bailando's FID_k step)."""
    ref = np.asarray(reference, np.float64)
    mu, sd = ref.mean(0), ref.std(0) + 1e-10
    return [(ref - mu) / sd] + [(np.asarray(o, np.float64) - mu) / sd for o in others]


def fid_k(real_features: np.ndarray, generated_features: np.ndarray) -> float:
    """FID_k: Fréchet distance between kinetic-feature sets, both standardised by the real set."""
    r, g = normalize_by(real_features, generated_features)
    return frechet_distance(r, g)


def mean_pairwise_distance(x: np.ndarray) -> float:
    """Div_k (Bailando): mean Euclidean distance over all pairs of a feature set."""
    x = np.asarray(x, np.float64)
    if len(x) < 2:
        return float("nan")
    d = np.sqrt(((x[:, None] - x[None]) ** 2).sum(-1))
    return float(d[np.triu_indices(len(x), 1)].mean())


def diversity_k(real_features: np.ndarray, generated_features: np.ndarray) -> float:
    """Div_k of the generated kinetic features, standardised by the real set's statistics."""
    _, g = normalize_by(real_features, generated_features)
    return mean_pairwise_distance(g)


# --- style accuracy --------------------------------------------------------------------


def style_accuracy(predicted, target) -> float:
    """Fraction of dances whose predicted style (by an independent classifier) is the asked one."""
    p, t = np.asarray(predicted), np.asarray(target)
    if p.shape != t.shape or p.size == 0:
        raise ValueError(f"need two equal, non-empty label lists, got {p.shape} and {t.shape}")
    return float((p == t).mean())
