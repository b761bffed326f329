"""Tempo estimation and dynamic-programming beat tracking (Ellis 2007) in numpy, with
librosa 0.11's defaults and tie-breaking (``librosa.feature.tempo`` and
``librosa.beat.beat_track`` on an onset envelope), without its numba kernels.

Memory stays flat in song length: the tempogram is averaged over time block by block.
"""

from __future__ import annotations

import numpy as np

TEMPOGRAM_BLOCK = 1024  # frames per block of the time-averaged tempogram (~15 MB of temporaries)


def mean_tempogram(onset: np.ndarray, win_length: int) -> np.ndarray:
    """Time average of the autocorrelation tempogram (``librosa.feature.tempogram``:
    centred Hann-windowed onset frames, autocorrelation, each frame scaled to max 1)."""
    onset = np.asarray(onset, np.float32)
    n = len(onset)
    half = win_length // 2
    padded = np.pad(onset, (half, half), mode="linear_ramp", end_values=(0, 0))
    window = (0.5 - 0.5 * np.cos(2 * np.pi * np.arange(win_length) / win_length)).astype(np.float32)
    n_pad = 2 * win_length
    total = np.zeros(win_length, np.float64)
    for start in range(0, n, TEMPOGRAM_BLOCK):
        stop = min(n, start + TEMPOGRAM_BLOCK)
        idx = np.arange(start, stop)[:, None] + np.arange(win_length)[None, :]
        frames = padded[idx] * window
        spec = np.fft.rfft(frames, n=n_pad, axis=1)
        acf = np.fft.irfft(spec.real**2 + spec.imag**2, n=n_pad, axis=1)[:, :win_length]
        peak = np.abs(acf).max(axis=1, keepdims=True)
        acf /= np.where(peak < np.finfo(np.float32).tiny, 1.0, peak)
        total += acf.sum(axis=0)
    return total / max(n, 1)


def estimate_tempo(
    onset: np.ndarray,
    frame_rate: float,
    start_bpm: float = 120.0,
    std_bpm: float = 1.0,
    ac_size: float = 8.0,
    max_tempo: float = 320.0,
) -> float:
    """Global tempo (BPM): the tempogram period that best fits a log-normal prior around
    ``start_bpm`` (``std_bpm`` octaves wide), as ``librosa.feature.tempo``."""
    win_length = int(np.floor(ac_size * frame_rate))
    tg = mean_tempogram(onset, win_length)
    bpms = np.full(win_length, np.inf)
    bpms[1:] = 60.0 * frame_rate / np.arange(1.0, win_length)
    with np.errstate(divide="ignore", invalid="ignore"):
        logprior = -0.5 * ((np.log2(bpms) - np.log2(start_bpm)) / std_bpm) ** 2
    logprior[: int(np.argmax(bpms < max_tempo))] = -np.inf
    return float(bpms[int(np.argmax(np.log1p(1e6 * tg) + logprior))])


def _local_score(onset: np.ndarray, frames_per_beat: float) -> np.ndarray:
    """Onset envelope (scaled by its std) smoothed by a Gaussian a beat wide."""
    onset = onset / (onset.std(ddof=1) + np.finfo(onset.dtype).tiny)
    fpb = frames_per_beat
    window = np.exp(-0.5 * (np.arange(-fpb, fpb + 1) * 32.0 / fpb) ** 2)
    full = np.convolve(onset, window)
    k = len(window)
    # librosa's "same" convolution skips the last tap: out[i] = sum_{m<K-1} w[m] x[i+K//2-m]
    out = full[k // 2 : k // 2 + len(onset)].copy()
    tail = np.arange(len(onset)) + k // 2 - (k - 1)
    ok = (tail >= 0) & (tail < len(onset))
    out[ok] -= window[k - 1] * onset[tail[ok]]
    return out


def _dynamic_program(score: np.ndarray, fpb: float, tightness: float):
    """Best chain of beats: cumscore[i] = score[i] + max_d (cumscore[i-d] - penalty(d)),
    d in [round(fpb/2), 2 fpb]. Blocks of round(fpb/2) frames only look back past the
    block, so each block is one vectorised step."""
    n = len(score)
    d_min, d_max = int(np.round(fpb / 2)), int(2 * fpb)
    d = np.arange(d_min, d_max + 1)
    penalty = tightness * (np.log(d) - np.log(fpb)) ** 2
    cum = np.zeros(n)
    back = np.full(n, -1, np.int64)
    step = max(1, d_min)
    for start in range(0, n, step):
        i = np.arange(start, min(n, start + step))
        loc = i[:, None] - d[None, :]
        cand = np.where(loc >= 0, cum[np.maximum(loc, 0)] - penalty[None, :], -np.inf)
        best = np.argmax(cand, axis=1)  # first maximum = nearest predecessor, as librosa
        best_score = cand[np.arange(len(i)), best]
        found = np.isfinite(best_score)
        cum[i] = score[i] + np.where(found, best_score, 0.0)
        back[i] = np.where(found, loc[np.arange(len(i)), best], -1)
    # Before the first strong enough frame no beat links back.
    above = np.flatnonzero(score >= 0.01 * score.max())
    first = above[0] if len(above) else n
    back[:first] = -1
    return back, cum


def _last_beat(cum: np.ndarray) -> int:
    """Last local maximum of the cumulative score above half the median of the maxima."""
    is_max = np.zeros(len(cum), bool)
    is_max[1:-1] = (cum[1:-1] > cum[:-2]) & (cum[1:-1] >= cum[2:])
    if len(cum) > 1:
        is_max[-1] = cum[-1] > cum[-2]
    if not is_max.any():
        return len(cum) - 1
    threshold = 0.5 * np.median(cum[is_max])
    ok = np.flatnonzero(is_max & (cum >= threshold))
    return int(ok[-1]) if len(ok) else len(cum) - 1


def _trim(score: np.ndarray, beats: np.ndarray) -> np.ndarray:
    """Drop leading/trailing frames whose local score is under half the RMS of the
    (smoothed) beat scores."""
    w = np.hanning(5)
    smooth = np.convolve(score[beats], w)[len(w) // 2 : len(score) + len(w) // 2]
    threshold = 0.5 * np.sqrt(np.mean(smooth**2)) if len(smooth) else 0.0
    keep = beats.copy()
    above = np.flatnonzero(score > threshold)
    if len(above) == 0:
        return np.zeros_like(beats)
    keep[: above[0]] = False
    keep[above[-1] + 1 :] = False
    return keep


def beat_track(
    onset: np.ndarray, frame_rate: float, bpm: float | None = None, start_bpm: float = 120.0, tightness: float = 100.0
) -> tuple[float, np.ndarray]:
    """(tempo BPM, beat frame indices) from an onset envelope, as
    ``librosa.beat.beat_track(onset_envelope=..., trim=True)``."""
    onset = np.asarray(onset, np.float64)
    if len(onset) < 2 or not np.any(onset):
        return 0.0, np.zeros(0, np.int64)
    if bpm is None:
        bpm = estimate_tempo(onset.astype(np.float32), frame_rate, start_bpm=start_bpm)
    fpb = float(np.round(frame_rate * 60.0 / bpm))
    score = _local_score(onset, fpb)
    back, cum = _dynamic_program(score, fpb, tightness)
    beats = np.zeros(len(onset), bool)
    n = _last_beat(cum)
    while n >= 0:
        beats[n] = True
        n = back[n]
    return float(bpm), np.flatnonzero(_trim(score, beats))


def tempo_from_beats(times: np.ndarray, fallback: float) -> float:
    """BPM from beat times: the mean of the inter-beat intervals within 25% of their
    median (skipped or doubled beats left out); ``fallback`` with fewer than 4 beats."""
    gaps = np.diff(np.asarray(times, np.float64))
    if len(gaps) < 3:
        return float(fallback)
    med = np.median(gaps)
    regular = gaps[np.abs(gaps - med) <= 0.25 * med]
    return float(60.0 / regular.mean()) if len(regular) else float(fallback)
