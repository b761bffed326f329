"""Procedural songs: drums, bass, chords and an arpeggio lead in 4/4, with sections of
different intensity (quiet intro and verse, loud chorus, sparse breaks) and the exact beat
and downbeat times as ground truth. Deterministic by seed; made at ``SAMPLE_RATE``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.signal import butter, sosfilt

from generator.contract.constants import FPS, SAMPLE_RATE

SR = SAMPLE_RATE
BEAT_FRAMES = (12, 22)  # beat period range in video frames
MAJOR = (0, 2, 4, 5, 7, 9, 11)
MINOR = (0, 2, 3, 5, 7, 8, 10)
# Chord progressions as scale degrees (0 = tonic), one chord a bar.
PROGRESSIONS = {
    "major": ((0, 4, 5, 3), (0, 5, 3, 4), (5, 3, 0, 4), (0, 3, 4, 3)),
    "minor": ((0, 5, 2, 6), (0, 3, 6, 2), (0, 6, 5, 6), (0, 5, 3, 4)),
}
# Section name -> (bars, intensity 0..1).
SECTIONS = {"intro": (2, 0.35), "verse": (4, 0.55), "chorus": (4, 1.0), "break": (2, 0.22), "outro": (2, 0.4)}
FORMS = (
    ("intro", "verse", "chorus", "break", "verse", "chorus", "chorus", "outro"),
    ("intro", "chorus", "verse", "break", "chorus", "verse", "chorus", "outro"),
    ("verse", "verse", "chorus", "break", "chorus", "verse", "chorus", "outro"),
)


@dataclass
class Song:
    samples: np.ndarray  # mono float32 at ``sample_rate``, peak about 0.9
    sample_rate: int
    tempo: float  # BPM
    beats: np.ndarray  # beat times (s)
    downbeats: np.ndarray  # first beat of each bar (s)
    sections: list = field(default_factory=list)  # [(start s, end s, name, intensity)]
    seed: int = 0

    @property
    def duration(self) -> float:
        return len(self.samples) / self.sample_rate

    def music(self, source: str | None = None):
        from generator.music import music_from_array

        return music_from_array(self.samples, self.sample_rate, source=source or f"<synthetic song {self.seed}>")

    def beats_json(self) -> dict:
        return {
            "tempo": round(self.tempo, 4),
            "beats": [round(float(b), 5) for b in self.beats],
            "downbeats": [round(float(b), 5) for b in self.downbeats],
            "sections": [[round(a, 4), round(b, 4), n, i] for a, b, n, i in self.sections],
        }


def _hz(midi: float) -> float:
    return 440.0 * 2 ** ((midi - 69) / 12)


def _env(n: int, attack: float, decay: float) -> np.ndarray:
    t = np.arange(n) / SR
    return np.minimum(1.0, t / max(attack, 1e-4)) * np.exp(-t / decay)


def _fade_out(x: np.ndarray, fraction: float = 0.35) -> np.ndarray:
    """A smooth tail, so a one-shot sound never ends in a click (which a beat tracker
    would hear as an onset)."""
    m = max(1, int(len(x) * fraction))
    x = x.copy()
    x[-m:] *= (0.5 + 0.5 * np.cos(np.linspace(0, np.pi, m))).astype(x.dtype)
    return x


def _kick(rng) -> np.ndarray:
    t = np.arange(int(0.38 * SR)) / SR
    f = 46 + 110 * np.exp(-t / 0.035)
    body = np.sin(2 * np.pi * np.cumsum(f) / SR) * np.exp(-t / rng.uniform(0.16, 0.26))
    click = rng.standard_normal(len(t)) * np.exp(-t / 0.004) * 0.3
    return _fade_out((body + click).astype(np.float32))


def _snare(rng) -> np.ndarray:
    n = int(0.3 * SR)
    t = np.arange(n) / SR
    noise = sosfilt(butter(2, [1200, 7000], "bandpass", fs=SR, output="sos"), rng.standard_normal(n))
    tone = np.sin(2 * np.pi * rng.uniform(170, 210) * t) * np.exp(-t / 0.05)
    return _fade_out((0.8 * noise * np.exp(-t / rng.uniform(0.07, 0.13)) + 0.5 * tone).astype(np.float32))


def _hat(rng, decay: float) -> np.ndarray:
    n = int(min(0.4, decay * 6) * SR)
    noise = sosfilt(butter(4, 6500, "highpass", fs=SR, output="sos"), rng.standard_normal(n))
    return _fade_out((noise * _env(n, 0.0005, decay)).astype(np.float32))


def _tone(freq: float, seconds: float, kind: str, decay: float, rng) -> np.ndarray:
    n = max(1, int(seconds * SR))
    t = np.arange(n) / SR
    if kind == "saw":  # two slightly detuned band-limited saws (first harmonics)
        wave = np.zeros(n)
        for detune in (1.0, 1.0 + rng.uniform(0.002, 0.006)):
            for k in range(1, 9):
                if k * freq * detune < SR / 2.2:
                    wave += np.sin(2 * np.pi * k * freq * detune * t) / k
        wave *= 0.5
    elif kind == "piano":  # electric-piano-like: sine + a fast-decaying bright partial
        wave = np.sin(2 * np.pi * freq * t) + 0.35 * np.sin(2 * np.pi * 2 * freq * t) * np.exp(-t / 0.08)
    else:  # square-ish lead
        wave = sum(np.sin(2 * np.pi * k * freq * t) / k for k in (1, 3, 5, 7) if k * freq < SR / 2.2)
    release = np.minimum(1.0, (n - np.arange(n)) / (0.01 * SR))
    return (wave * _env(n, 0.004, decay) * release).astype(np.float32)


def _add(track: np.ndarray, sound: np.ndarray, at: float, gain: float) -> None:
    i = int(round(at * SR))
    if i >= len(track) or i < 0:
        return
    m = min(len(sound), len(track) - i)
    track[i : i + m] += gain * sound[:m]


def random_tempo(rng: np.random.Generator) -> float:
    """A tempo of 82-150 BPM whose beat lasts a whole number of video frames (12-22): the
    project's beat tracker works on a 30 fps onset envelope with integer-frame beat periods
    and drifts off fractional ones over a long song."""
    return 60.0 * FPS / int(rng.integers(BEAT_FRAMES[0], BEAT_FRAMES[1] + 1))


def song_plan(form: tuple[str, ...], n_bars: int) -> list[tuple[str, int, int]]:
    """[(section, first bar, bars)] filling ``n_bars``: the form repeats, and the song always
    ends on an outro (a sparse ending also keeps the beat tracker from trimming the last
    loud section, whose onsets are the densest)."""
    outro = min(2, n_bars // 4)
    plan, bar, i = [], 0, 0
    while bar < n_bars - outro:
        name = form[i % len(form)]
        if name == "outro":
            i += 1
            continue
        bars = min(SECTIONS[name][0], n_bars - outro - bar)
        plan.append((name, bar, bars))
        bar += bars
        i += 1
    if outro:
        plan.append(("outro", bar, outro))
    return plan


def make_song(seed: int, seconds: float = 30.0, tempo: float | None = None) -> Song:
    """A song of ``seconds`` at ``tempo`` BPM (by default ``random_tempo``)."""
    rng = np.random.default_rng(seed)
    tempo = float(random_tempo(rng) if tempo is None else tempo)
    beat = 60.0 / tempo
    mode = "minor" if rng.random() < 0.5 else "major"
    scale = MINOR if mode == "minor" else MAJOR
    root = int(rng.integers(36, 44))  # bass tonic, C2..G2
    prog = PROGRESSIONS[mode][rng.integers(len(PROGRESSIONS[mode]))]
    form = FORMS[rng.integers(len(FORMS))]
    offset = float(rng.uniform(0.05, 0.35))  # the first beat
    n = int(round(seconds * SR))
    kick, snare = _kick(rng), _snare(rng)
    hat_c, hat_o = _hat(rng, 0.025), _hat(rng, 0.12)
    drums = np.zeros(n, np.float32)
    bass = np.zeros(n, np.float32)
    keys = np.zeros(n, np.float32)
    lead = np.zeros(n, np.float32)
    chord_kind = "saw" if rng.random() < 0.5 else "piano"
    kick_pattern = (0, 1, 2, 3) if (tempo > 118 or rng.random() < 0.4) else (0, 2)
    syncopation = rng.random() < 0.6

    cache: dict = {}

    def tone(freq: float, seconds: float, kind: str, decay: float) -> np.ndarray:
        key = (round(freq, 3), round(seconds, 4), kind, round(decay, 4))
        if key not in cache:
            cache[key] = _tone(freq, seconds, kind, decay, rng)
        return cache[key]

    def degree(d: int, octave: int = 0) -> int:
        return root + scale[d % 7] + 12 * (d // 7 + octave)

    beats, downbeats, sections = [], [], []
    plan = song_plan(form, n_bars=int(np.ceil((seconds - offset) / (4 * beat))))
    for section_index, (name, first_bar, bars) in enumerate(plan):
        intensity = SECTIONS[name][1]
        start = t = offset + first_bar * 4 * beat
        for b in range(bars):
            bar = first_bar + b
            chord = prog[bar % len(prog)]
            downbeats.append(t)
            notes = [degree(chord + i, 1) for i in (0, 2, 4)] + ([degree(chord + 6, 1)] if rng.random() < 0.3 else [])
            for k in range(4):
                bt = t + k * beat
                if bt < seconds:
                    beats.append(bt)
                vel = rng.uniform(0.85, 1.0)
                # Drums.
                if name == "break":
                    if k == 0:
                        _add(drums, kick, bt, 0.5 * vel)
                    _add(drums, hat_c, bt, 0.25 * vel)
                else:
                    if k in kick_pattern or k == 0:
                        _add(drums, kick, bt, (0.6 + 0.4 * intensity) * vel)
                    if syncopation and k == 2 and intensity > 0.9 and b % 2 == 1:
                        _add(drums, kick, bt + beat / 2, 0.6 * vel)
                    if k in (1, 3) and name != "intro":
                        _add(drums, snare, bt, (0.25 + 0.55 * intensity) * vel)
                    subdiv = 4 if intensity > 0.9 else 2
                    for s in range(subdiv):
                        accent = 1.0 if s == 0 else (0.5 if s % 2 == 0 else 0.3)
                        sound = hat_o if (intensity > 0.9 and s == subdiv // 2 and k % 2 == 1) else hat_c
                        _add(drums, sound, bt + s * beat / subdiv, (0.15 + 0.2 * intensity) * accent * vel)
                # Bass: eighth notes on the chord root (not in the sparse intro, breaks and outro).
                if name not in ("break", "intro", "outro"):
                    for s in range(2):
                        octave = 1 if (intensity > 0.9 and s == 1 and k % 2 == 1) else 0
                        f = _hz(degree(chord, octave))
                        _add(
                            bass,
                            tone(f, beat / 2 * 0.95, "saw", beat * 0.8),
                            bt + s * beat / 2,
                            (0.35 + 0.35 * intensity) * (1.0 if s == 0 else 0.7),
                        )
                # Chords: one held chord a bar (verse, intro, outro) or stabs on each beat (chorus, break).
                held = name in ("verse", "intro", "outro")
                if not held or k == 0:
                    length = beat * (3.9 if held else 0.9 if name != "chorus" else 0.6)
                    for m in notes:
                        _add(
                            keys,
                            tone(_hz(m), length, chord_kind, length * 0.7),
                            bt,
                            (0.12 + 0.1 * intensity) / len(notes) * 3,
                        )
                # Lead: an arpeggio of the chord on eighths in the chorus.
                if intensity > 0.9:
                    for s in range(2):
                        m = notes[(k * 2 + s) % len(notes)] + 12
                        _add(
                            lead,
                            tone(_hz(m), beat / 2, "square", beat / 5),
                            bt + s * beat / 2,
                            0.06 * (1.0 if s == 0 else 0.6),
                        )
            t += 4 * beat
        sections.append((start, min(t, seconds), name, intensity))

    lp = lambda cutoff, x: sosfilt(butter(2, cutoff, "lowpass", fs=SR, output="sos"), x)
    # Side-chain "pumping": the tonal parts duck under every beat, as dance mixes do,
    # which also keeps the beat clear to a tracker in the busy sections.
    duck = np.ones(n, np.float32)
    since = np.arange(int(0.6 * beat * SR)) / SR
    dip = (0.75 * np.exp(-since / (0.22 * beat))).astype(np.float32)
    for bt in beats:
        i = int(round(bt * SR))
        m = min(len(dip), n - i)
        duck[i : i + m] = np.minimum(duck[i : i + m], 1 - dip[:m])
    mix = drums + duck * (lp(900, bass) + lp(3500, keys) + lp(5000, lead))
    # Section loudness: quiet verses and breaks, a loud chorus (ramped over 50 ms).
    level = np.full(n, SECTIONS["verse"][1], np.float32)
    for start, stop, _, intensity in sections:
        level[int(start * SR) : int(stop * SR)] = intensity
    level[: int(offset * SR)] = sections[0][3] if sections else 1.0
    ramp = int(0.05 * SR)
    level = np.convolve(level, np.ones(ramp) / ramp, mode="same").astype(np.float32)
    mix *= 0.3 + 0.7 * level
    mix = np.tanh(0.8 * mix) / np.tanh(0.8)
    fade = min(n, int(0.05 * SR))
    mix[n - fade :] *= np.linspace(1, 0, fade)
    mix = (0.9 * mix / (np.abs(mix).max() + 1e-9)).astype(np.float32)
    return Song(mix, SR, tempo, np.array(beats), np.array([d for d in downbeats if d < seconds]), sections, seed)


DEMO_SEED, DEMO_SECONDS = 6, 14.0  # renderer/assets/demo_song.ogg: 112.5 BPM, intro-chorus-outro


def write_song(song: Song, path) -> None:
    """Write a song as WAV, FLAC or OGG Vorbis (by the file's suffix), atomically."""
    import soundfile as sf
    from generator.contract.files import atomic_path

    with atomic_path(path) as tmp:
        fmt = {".ogg": ("OGG", "VORBIS"), ".flac": ("FLAC", "PCM_16")}.get(str(tmp.suffix).lower(), ("WAV", "PCM_16"))
        sf.write(str(tmp), song.samples, song.sample_rate, format=fmt[0], subtype=fmt[1])
