"""Music features and beats of the audio received so far (causal), for live dancing.

``LiveFeatures.push(samples)`` takes mono float32 at ``SAMPLE_RATE`` as it arrives;
``update()`` returns the (T, 36) feature rows of every frame whose audio has arrived, the
same columns as ``generator.music.music_features``:

- frame-local columns (MFCC, chroma, pitch, RMS, onset) come from the same analysis as
  offline (``music._chunk_features``) over a short segment: ``CONTEXT_FRAMES`` of audio
  before the new frames (the longest CQT filter's half width) and nothing after. The last
  ``RECOMPUTE_FRAMES`` rows, analysed with too little audio to their right, are provisional
  and are computed again when more audio has come;
- loudness: the offline song is scaled to one RMS over the whole song; live, the gain is the
  running RMS of everything received so far (silence does not blow it up: ``MAX_GAIN``);
- the beat flag: ``LiveBeats`` estimates tempo and beat phase over the last
  ``TEMPO_WINDOW_S`` of onset envelope and flags the beats it predicts; a frame's flag is
  fixed once it is ``fixed_after`` frames behind the newest frame (a window that moves with
  the music: a tempo change is followed within that window).
"""

from __future__ import annotations

import numpy as np

from generator.beats import estimate_tempo
from generator.contract.constants import BEAT, FPS, HOP_LENGTH, N_FEATURES, ONSET, SAMPLE_RATE
from generator.music import CQT_HOP, TARGET_RMS, _chunk_features

CONTEXT_FRAMES = 12  # audio left of the new frames: the C1 CQT filter's half width (~0.26 s)
RECOMPUTE_FRAMES = 8  # rows nearest the audio's edge, computed again as more arrives
MAX_GAIN = 100.0  # the gain of near-silence (RMS 1e-3): noise is not pumped up to music
KEEP_SECONDS = 12.0  # audio kept for analysis (memory flat in the song's length)
TEMPO_WINDOW_S = 8.0  # onset history a tempo and phase estimate looks at
MIN_BPM, MAX_BPM = 60.0, 200.0


class LiveBeats:
    """Tempo (BPM) and beat phase from the onset envelope so far; predicts beats ahead."""

    def __init__(self, fps: float = FPS, window_s: float = TEMPO_WINDOW_S):
        self.fps = float(fps)
        self.window = int(round(window_s * fps))
        self.bpm = 0.0
        self.period = 0.0  # frames per beat
        self.anchor = None  # a beat position (fractional frame)

    def update(self, onset: np.ndarray) -> None:
        """Re-estimate from the whole envelope so far ``onset`` (only its last window is read)."""
        env = np.asarray(onset[-self.window :], np.float64)
        if len(env) < 2 * self.fps or env.std() < 1e-6:
            return  # too little music, or silence: keep the last estimate
        bpm = estimate_tempo(env.astype(np.float32), self.fps)
        bpm = float(np.clip(bpm, MIN_BPM, MAX_BPM))
        lag = self.fps * 60.0 / bpm
        # The tempogram's period is a whole frame; a comb over the window refines period and phase.
        env = env - env.mean()
        n = len(env)
        periods = lag + np.linspace(-0.6, 0.6, 13)
        best = (-np.inf, lag, 0.0)
        for p in periods:
            phases = np.arange(0.0, p, 0.25)
            # beats counted back from the newest frame: the latest ones weigh most
            k = np.arange(int(n // p))
            pos = (n - 1 - phases[:, None]) - k[None, :] * p
            ok = pos >= 0
            vals = np.interp(np.where(ok, pos, 0), np.arange(n), env) * ok
            weight = np.exp(-k * p / (0.5 * n))[None, :]
            score = (vals * weight).sum(1) / max(1.0, weight.sum())
            i = int(np.argmax(score))
            if score[i] > best[0]:
                best = (score[i], p, phases[i])
        _, p, phase = best
        base = len(onset) - n
        self.period, self.bpm = float(p), float(60.0 * self.fps / p)
        self.anchor = base + (n - 1 - phase)

    def beats_between(self, start: int, stop: int) -> np.ndarray:
        """Predicted beat frames in [start, stop) (empty before the first estimate)."""
        if self.anchor is None or self.period <= 0:
            return np.zeros(0, np.int64)
        first = np.ceil((start - self.anchor) / self.period)
        pos = self.anchor + np.arange(first, first + (stop - start) / self.period + 2) * self.period
        frames = np.floor(pos + 0.5).astype(np.int64)  # envelope frame k is centred mid-frame
        return frames[(frames >= start) & (frames < stop)]


class LiveFeatures:
    """Causal (T, 36) features of a stream of mono audio at ``SAMPLE_RATE``."""

    def __init__(self, fixed_after: int = 24, max_gain: float = MAX_GAIN):
        self.hop = HOP_LENGTH
        self._audio = np.zeros(0, np.float32)
        self._audio_start = 0  # absolute sample index of _audio[0]
        self.received = 0  # samples pushed
        self._energy = 0.0
        self.max_gain = float(max_gain)
        self.rows = np.zeros((0, N_FEATURES), np.float32)
        self.final = 0  # rows [0, final) are done (no longer recomputed)
        self.beats = LiveBeats()
        self.fixed_after = int(fixed_after)
        self._flags_fixed = 0

    @property
    def seconds(self) -> float:
        return self.received / SAMPLE_RATE

    @property
    def gain(self) -> float:
        rms = np.sqrt(self._energy / max(1, self.received))
        return float(min(self.max_gain, TARGET_RMS / max(rms, 1e-12)))

    def push(self, samples: np.ndarray) -> None:
        """Append mono float32 samples at ``SAMPLE_RATE`` (the stream's own loudness)."""
        y = np.asarray(samples, np.float32).reshape(-1)
        if not np.isfinite(y).all():
            y = np.nan_to_num(y, nan=0.0, posinf=0.0, neginf=0.0)
        self._energy += float(np.dot(y.astype(np.float64), y))
        self.received += len(y)
        self._audio = np.concatenate([self._audio, y])
        keep = int(KEEP_SECONDS * SAMPLE_RATE)
        if len(self._audio) > 2 * keep:  # drop old audio in big steps (no copy per push)
            cut = len(self._audio) - keep
            self._audio, self._audio_start = self._audio[cut:], self._audio_start + cut

    def available_frames(self) -> int:
        """Frames whose audio has arrived: frame k needs samples up to (k + 1) * hop."""
        return max(0, self.received // self.hop - 1)

    def update(self) -> np.ndarray:
        """All feature rows so far (T, 36), T = ``available_frames()``; rows past ``final`` may
        still change on the next update."""
        import soxr

        stop = self.available_frames()
        start = max(0, min(self.final, stop))
        if stop <= start:
            return self.rows
        a = max(0, start - CONTEXT_FRAMES)
        hop = self.hop
        lo = a * hop - self._audio_start
        if lo < 0:  # cannot happen with KEEP_SECONDS >> context; kept safe
            a, lo = -(-self._audio_start // hop), (-(-self._audio_start // hop)) * hop - self._audio_start
        y = self._audio[lo : lo + (stop - a) * hop + hop] * np.float32(self.gain)
        seg = y[hop // 2 : (stop - a) * hop + hop // 2]
        seg_cqt = soxr.resample(y, SAMPLE_RATE, FPS * CQT_HOP).astype(np.float32)
        part = _chunk_features(seg, seg_cqt[CQT_HOP // 2 :], stop - a)
        rows = np.zeros((stop, N_FEATURES), np.float32)
        rows[:start] = self.rows[:start]
        rows[start:stop] = part[start - a :]
        rows[: self._flags_fixed, BEAT] = self.rows[: self._flags_fixed, BEAT]
        self.final = max(self.final, stop - RECOMPUTE_FRAMES)
        self.rows = rows
        self._update_beats()
        return self.rows

    def _update_beats(self) -> None:
        n = len(self.rows)
        self.beats.update(self.rows[: max(0, n - RECOMPUTE_FRAMES // 2), ONSET])
        lo = self._flags_fixed
        self.rows[lo:, BEAT] = 0.0
        self.rows[self.beats.beats_between(lo, n), BEAT] = 1.0
        self._flags_fixed = max(lo, n - self.fixed_after)
