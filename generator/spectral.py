"""Frame-wise audio analysis in plain numpy: the librosa algorithms the music features use
(mel spectrogram, MFCC, RMS, onset strength, constant-Q chroma, YIN pitch), with librosa's
default parameters and frame conventions (centred frames, zero padding).

Why not librosa itself: importing its beat, pitch and onset modules compiles numba code
(guvectorize with ``cache=False`` recompiles in every process), which made each CLI run
wait 5-35 s. These functions give the same numbers (checked against librosa 0.11 by
``benchmarks/features.py --compare-librosa``) with nothing to compile.
"""

from __future__ import annotations

import numpy as np

TINY32 = np.finfo(np.float32).tiny


def frame_view(y: np.ndarray, frame_length: int, hop: int, pad: int) -> np.ndarray:
    """(n_frames, frame_length) strided view of ``y`` zero-padded by ``pad`` on both sides;
    frame t starts at padded sample t*hop, so with pad = frame_length//2 it is centred on
    sample t*hop (librosa's ``center=True``). n_frames = 1 + (len + 2 pad - frame_length)//hop."""
    yp = np.pad(np.asarray(y, np.float32), (pad, pad))
    if len(yp) < frame_length:
        yp = np.pad(yp, (0, frame_length - len(yp)))
    n = 1 + (len(yp) - frame_length) // hop
    return np.lib.stride_tricks.as_strided(yp, (n, frame_length), (yp.strides[0] * hop, yp.strides[0]), writeable=False)


def hann(n: int) -> np.ndarray:
    """Periodic Hann window (``scipy.signal.get_window('hann', n)``)."""
    return (0.5 - 0.5 * np.cos(2 * np.pi * np.arange(n) / n)).astype(np.float32)


BLOCK_FRAMES = 256  # frames transformed at once: bounds the FFT temporaries to a few MB


def power_spectrogram(y: np.ndarray, n_fft: int, hop: int) -> np.ndarray:
    """|STFT|^2, Hann window, centred frames: (n_fft//2 + 1, n_frames) float32."""
    frames = frame_view(y, n_fft, hop, n_fft // 2)
    window = hann(n_fft)
    out = np.empty((n_fft // 2 + 1, len(frames)), np.float32)
    for a in range(0, len(frames), BLOCK_FRAMES):
        spec = np.fft.rfft(frames[a : a + BLOCK_FRAMES] * window, axis=1)
        out[:, a : a + BLOCK_FRAMES] = (spec.real**2 + spec.imag**2).T
    return out


def _hz_to_mel(f):
    """Slaney's mel scale (librosa's default, htk=False): linear below 1 kHz, log above."""
    f = np.asarray(f, np.float64)
    lin = f / (200.0 / 3)
    logstep = np.log(6.4) / 27.0
    return np.where(f >= 1000.0, 15.0 + np.log(np.maximum(f, 1e-10) / 1000.0) / logstep, lin)


def _mel_to_hz(m):
    m = np.asarray(m, np.float64)
    logstep = np.log(6.4) / 27.0
    return np.where(m >= 15.0, 1000.0 * np.exp(logstep * (m - 15.0)), m * (200.0 / 3))


def mel_filterbank(
    sr: float, n_fft: int, n_mels: int = 128, fmin: float = 0.0, fmax: float | None = None
) -> np.ndarray:
    """Slaney-normalized triangular mel filters (n_mels, n_fft//2 + 1) float32."""
    fmax = sr / 2 if fmax is None else fmax
    fft_freqs = np.fft.rfftfreq(n_fft, 1.0 / sr)
    mel_f = _mel_to_hz(np.linspace(_hz_to_mel(fmin), _hz_to_mel(fmax), n_mels + 2))
    fdiff = np.diff(mel_f)
    ramps = mel_f[:, None] - fft_freqs[None, :]
    lower = -ramps[:-2] / fdiff[:-1, None]
    upper = ramps[2:] / fdiff[1:, None]
    weights = np.maximum(0, np.minimum(lower, upper))
    weights *= (2.0 / (mel_f[2:] - mel_f[:-2]))[:, None]
    return weights.astype(np.float32)


def power_to_db(S: np.ndarray, amin: float = 1e-10) -> np.ndarray:
    """10 log10(max(S, amin)) with ref 1 and no top_db clipping (song-independent floor)."""
    return (10.0 * np.log10(np.maximum(S, amin))).astype(np.float32)


def dct_matrix(n_out: int, n_in: int) -> np.ndarray:
    """Orthonormal DCT-II rows (``scipy.fft.dct(type=2, norm='ortho')``), (n_out, n_in)."""
    k = np.arange(n_out)[:, None]
    n = np.arange(n_in)[None, :]
    m = np.cos(np.pi * k * (2 * n + 1) / (2 * n_in)) * np.sqrt(2.0 / n_in)
    m[0] /= np.sqrt(2.0)
    return m.astype(np.float32)


def rms(y: np.ndarray, frame_length: int, hop: int) -> np.ndarray:
    """Root mean square of centred, zero-padded frames (``librosa.feature.rms``)."""
    yp = np.pad(np.asarray(y, np.float64), (frame_length // 2, frame_length // 2))
    n = 1 + (len(yp) - frame_length) // hop
    csum = np.concatenate([[0.0], np.cumsum(yp * yp)])
    start = np.arange(n) * hop
    power = (csum[start + frame_length] - csum[start]) / frame_length
    return np.sqrt(np.maximum(power, 0)).astype(np.float32)


def onset_strength(log_mel: np.ndarray, n_fft: int, hop: int) -> np.ndarray:
    """Spectral flux of a log-mel spectrogram (``librosa.onset.onset_strength(S=...)``):
    mean positive first difference over bands, delayed by 1 + n_fft // (2 hop) frames
    as librosa does so that the peak sits on the onset rather than before it."""
    flux = np.maximum(0.0, log_mel[:, 1:] - log_mel[:, :-1]).mean(axis=0)
    shift = 1 + n_fft // (2 * hop)
    return np.concatenate([np.zeros(shift, np.float32), flux])[: log_mel.shape[1]].astype(np.float32)


# --- constant-Q transform (librosa.cqt's multirate algorithm) --------------------------


def _cqt_basis(freqs: np.ndarray, sr: float, alpha: float, sparsity: float = 0.01):
    """Frequency-domain Hann-windowed wavelets for one octave (librosa's __vqt_filter_fft):
    returns (basis (n, n_fft//2 + 1) complex64, n_fft)."""
    q = 1.0 / alpha
    lengths = q * sr / freqs
    n_fft = int(2.0 ** np.ceil(np.log2(lengths.max())))
    basis = np.zeros((len(freqs), n_fft), np.complex128)
    for i, (length, f) in enumerate(zip(lengths, freqs)):
        t = np.arange(np.floor(-length / 2), np.floor(length / 2))
        sig = np.exp(2j * np.pi * f * t / sr)
        sig *= 0.5 - 0.5 * np.cos(2 * np.pi * np.arange(len(sig)) / len(sig))
        sig /= np.abs(sig).sum()
        start = (n_fft - len(sig)) // 2
        basis[i, start : start + len(sig)] = sig
    basis *= lengths[:, None] / n_fft
    fft_basis = np.fft.fft(basis, axis=1)[:, : n_fft // 2 + 1]
    # Drop the smallest coefficients holding ``sparsity`` of each row's L1 mass.
    mags = np.abs(fft_basis)
    srt = np.sort(mags, axis=1)
    cum = np.cumsum(srt / mags.sum(axis=1, keepdims=True), axis=1)
    thresh = srt[np.arange(len(freqs)), np.argmin(cum < sparsity, axis=1)]
    fft_basis[mags < thresh[:, None]] = 0
    return fft_basis.astype(np.complex64), n_fft


def cqt_magnitude(
    y: np.ndarray, sr: float, hop: int, fmin: float, n_bins: int = 84, bins_per_octave: int = 12
) -> np.ndarray:
    """|CQT| (n_bins, 1 + len(y)//hop) float32, as ``np.abs(librosa.cqt(y, sr=sr,
    hop_length=hop, fmin=fmin, n_bins=n_bins, bins_per_octave=bins_per_octave))``: each
    octave is analysed at the highest rate it needs, halving the signal (soxr HQ) and the
    hop between octaves, so ``hop`` must be divisible by 2**(octaves - 1)."""
    import soxr

    n_oct = int(np.ceil(n_bins / bins_per_octave))
    if hop % (2 ** (n_oct - 1)):
        raise ValueError(f"CQT hop {hop} must be divisible by 2**{n_oct - 1}")
    freqs = fmin * 2.0 ** (np.arange(n_bins) / bins_per_octave)
    r = 2.0 ** (2.0 / bins_per_octave)
    alpha = (r - 1) / (r + 1)
    n_frames = 1 + len(y) // hop
    out = np.zeros((n_bins, n_frames), np.float32)
    my_y, my_sr, my_hop = np.asarray(y, np.float32), float(sr), hop
    for octave in range(n_oct):
        hi = n_bins - octave * bins_per_octave
        lo = max(0, hi - bins_per_octave)
        basis, n_fft = _cqt_basis(freqs[lo:hi], my_sr, alpha)
        basis *= np.sqrt(sr / my_sr)
        frames = frame_view(my_y, n_fft, my_hop, n_fft // 2)
        resp = basis @ np.fft.rfft(frames, axis=1).T.astype(np.complex64)
        n = min(n_frames, resp.shape[1])
        out[lo:hi, :n] = np.abs(resp[:, :n])
        if octave < n_oct - 1:
            target = int(np.ceil(len(my_y) / 2))
            my_y = soxr.resample(my_y, 2, 1, quality="HQ").astype(np.float32)
            my_y = np.pad(my_y[:target], (0, max(0, target - len(my_y)))) * np.float32(np.sqrt(2.0))
            my_sr /= 2
            my_hop //= 2
    lengths = sr / (alpha * freqs)
    return (out / np.sqrt(lengths)[:, None]).astype(np.float32)


def chroma_from_cqt(C: np.ndarray, bins_per_octave: int = 12) -> np.ndarray:
    """Fold a C-based CQT (first bin a C) into 12 pitch classes, each frame scaled to max 1
    (``librosa.feature.chroma_cqt(C=...)`` with fmin C1)."""
    n_oct = int(np.ceil(C.shape[0] / bins_per_octave))
    pad = n_oct * bins_per_octave - C.shape[0]
    chroma = np.pad(C, ((0, pad), (0, 0))).reshape(n_oct, bins_per_octave, -1).sum(axis=0)
    peak = chroma.max(axis=0, keepdims=True)
    return (chroma / np.where(peak < TINY32, 1.0, peak)).astype(np.float32)


# --- YIN pitch ------------------------------------------------------------------------


def yin(
    y: np.ndarray, fmin: float, fmax: float, sr: float, frame_length: int, hop: int, trough_threshold: float = 0.1
) -> np.ndarray:
    """Fundamental frequency (Hz) per centred frame, ``librosa.yin`` (0.11): cumulative
    mean normalized difference, first trough under the threshold (else the global
    minimum), refined by parabolic interpolation."""
    frames = frame_view(y, frame_length, hop, frame_length // 2)  # float32, as librosa
    min_period = int(np.floor(sr / fmax))
    max_period = min(int(np.ceil(sr / fmin)), frame_length - 1)
    out = np.empty(len(frames), np.float32)
    for a in range(0, len(frames), BLOCK_FRAMES):
        period = _yin_period(frames[a : a + BLOCK_FRAMES], min_period, max_period, trough_threshold)
        out[a : a + BLOCK_FRAMES] = sr / period
    return out


def _yin_period(frames: np.ndarray, min_period: int, max_period: int, threshold: float) -> np.ndarray:
    n_pad = 2 * frames.shape[1]  # >= 2 L - 1: linear, not circular, autocorrelation
    spec = np.fft.rfft(frames, n=n_pad, axis=1)
    acf = np.fft.irfft(spec.real**2 + spec.imag**2, n=n_pad, axis=1)[:, : max_period + 1]
    acf = acf.astype(np.float64)
    energy = np.cumsum(np.square(frames[:, :max_period], dtype=np.float64), axis=1)
    diff = np.zeros((len(frames), max_period + 1))
    diff[:, 1:] = 2 * (acf[:, :1] - acf[:, 1:]) - energy
    numerator = diff[:, min_period:]
    cummean = np.cumsum(diff[:, 1:], axis=1) / np.arange(1, max_period + 1)
    denominator = cummean[:, min_period - 1 :]
    d = numerator / (denominator + np.finfo(np.float64).tiny)
    # Parabolic interpolation offsets (0 at the ends and where the fit would jump a bin).
    a = d[:, 2:] + d[:, :-2] - 2 * d[:, 1:-1]
    b = (d[:, 2:] - d[:, :-2]) / 2
    shift = np.zeros_like(d)
    with np.errstate(divide="ignore", invalid="ignore"):
        shift[:, 1:-1] = np.where(np.abs(b) >= np.abs(a), 0.0, -b / a)
    trough = np.zeros(d.shape, bool)
    trough[:, 1:-1] = (d[:, 1:-1] < d[:, :-2]) & (d[:, 1:-1] <= d[:, 2:])
    trough[:, -1] = d[:, -1] < d[:, -2]
    trough[:, 0] = d[:, 0] < d[:, 1]
    below = trough & (d < threshold)
    period = np.where(below.any(axis=1), np.argmax(below, axis=1), np.argmin(d, axis=1))
    return min_period + period + shift[np.arange(len(d)), period]
