"""Music offset and frame rate of each ballroom mocap sequence, estimated from the data.

The ballroom set (``train.data.datasets.load_ballroom``) says where each dance sits in its song
(config ``start_position``) and, implicitly, at what rate its skeleton frames were stored;
both are doubtful (docs/ballroom_sync.md). This module estimates them by aligning the
dance's kinetic beats with the music and judges the estimate without fooling itself:

* **Signals.** Music: the beats of the project's tracker (``generator.music.tempo_and_beats``,
  the beats every BAS here is measured against) as Gaussian impulses, or the onset envelope.
  Motion: the dance beats of the loader's own 2D poses (``train.evaluation.metrics.dance_beats``) as
  impulses, or the negative 3D joint speed (dance beats are speed minima). Both on a
  ``GRID_HZ`` = 90 Hz grid (hop ``HOP_LENGTH / 3``: 11.1 ms offset steps).
* **Search.** For each candidate frame rate (a log grid around the loader's rate, then a
  fine grid around the best) the normalized cross-correlation over every offset from
  ``min_offset`` to the end of the song (one FFT); the best (fps, offset) wins. Confidence =
  the correlation peak over the highest value at least half a beat away (1 = ambiguous).
* **Judging** (``judge_sequence``): BAS over music beats (sigma 0.1 s) at the estimate, at the
  config's alignment, half a beat shifted, at random offsets, on the later half of the dance
  fitted on its first half only (a held-out check a lucky peak cannot pass), and after
  fitting the same dance to a *wrong* song of its style (what the search alone produces).

``estimate_ballroom_sync`` gives every sequence's ``SyncEstimate`` and keeps them in a JSON
file under a cache folder the caller names (never in the repository). Measured on all 37
sequences: the estimate does not verify for any style (docs/ballroom_sync.md), so
``load_ballroom`` keeps the config alignment.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.signal import fftconvolve

from generator.contract.constants import FPS, HOP_LENGTH, SAMPLE_RATE
from generator.contract.errors import InputError
from train.evaluation.metrics import beat_align_score, dance_beats
from train.data.mocap import from_ballroom_mocap, mocap_to_joints3d
from generator.music import load_music, onset_envelope, track_beats
from generator.contract.poses import PoseSequence

from train.data.datasets import BallroomSequence, ballroom_index, read_ballroom_skeletons

GRID_HZ = SAMPLE_RATE / (HOP_LENGTH / 3)  # 90 Hz: offsets in steps of 11.1 ms
CACHE_NAME = "ballroom_sync.json"
CACHE_FORMAT = 1
POSE_SIZE = (256, 256)


@dataclass(frozen=True)
class SyncSettings:
    motion: str = "kinetic"  # "kinetic": dance-beat impulses | "speed": negative 3D joint speed
    music: str = "beats"  # "beats": tracker beat impulses | "onset": onset envelope
    sigma: float = 0.05  # s, width of the Gaussian impulses
    fps_span: float = 0.1  # candidate rates: base_fps * exp(linspace(-span, span, fps_steps))
    fps_steps: int = 41
    refine_span: float = 0.006  # then best * exp(linspace(-refine_span, refine_span, refine_steps))
    refine_steps: int = 13
    min_offset: float = -2.0  # s: the dance may start this much before the song

    def __post_init__(self):
        if self.motion not in ("kinetic", "speed") or self.music not in ("beats", "onset"):
            raise ValueError(f"motion must be kinetic|speed and music beats|onset, got {self.motion!r}, {self.music!r}")
        if not (self.sigma > 0 and self.fps_span >= 0 and self.fps_steps >= 1 and self.refine_steps >= 1):
            raise ValueError(f"bad sync settings: {self}")

    def key(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)


@dataclass
class SyncEstimate:
    name: str
    style: str
    offset_s: float  # song time of skeleton frame 0
    fps: float  # skeleton frame rate
    score: float  # normalized cross-correlation at the estimate
    confidence: float  # peak / highest value >= half a beat away (1 = ambiguous)
    base_fps: float  # the loader's rate (ballroom_index)
    config_offset_s: float  # config start_position / 25

    def to_json(self) -> dict:
        return {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in asdict(self).items()}

    @classmethod
    def from_json(cls, d: dict) -> SyncEstimate:
        return cls(**{k: d[k] for k in cls.__dataclass_fields__})


@dataclass
class MusicTrack:
    beats: np.ndarray  # s, the project's beat tracker on the whole song
    tempo: float  # BPM
    onset: np.ndarray  # (T,) onset envelope at FPS
    duration: float  # s

    @property
    def beat_period(self) -> float:
        return float(np.median(np.diff(self.beats))) if len(self.beats) > 1 else 60.0 / max(self.tempo, 1e-6)


@dataclass
class MotionTrack:
    name: str
    style: str
    keypoints: np.ndarray  # (T, 21, 2) the loader's 2D poses at native frames
    confidence: np.ndarray  # (T, 21)
    speed: np.ndarray  # (T,) mean 3D joint speed per native frame (root travel included)
    base_fps: float
    config_offset_s: float
    _beats: dict = field(default_factory=dict, repr=False)

    @property
    def frames(self) -> int:
        return len(self.speed)

    def beat_times(self, fps: float) -> np.ndarray:
        """Dance-beat times (s from frame 0) of the poses played at ``fps``, measured as the
        loader serves them: resampled to FPS, then ``dance_beats``."""
        key = round(float(fps), 6)
        if key not in self._beats:
            poses = PoseSequence(self.keypoints, self.confidence, float(fps), POSE_SIZE).resample(FPS)
            self._beats[key] = dance_beats(poses, FPS)
        return self._beats[key]


def music_track(audio: str | os.PathLike) -> MusicTrack:
    music = load_music(audio)
    onset = onset_envelope(music)
    tempo, beats = track_beats(onset)
    return MusicTrack(np.asarray(beats, np.float64), float(tempo), onset.astype(np.float64), music.duration)


def motion_track(seq: BallroomSequence) -> MotionTrack:
    s, c = read_ballroom_skeletons(seq.folder)
    kp, cf = from_ballroom_mocap(s, POSE_SIZE, center=c)
    joints, _ = mocap_to_joints3d(s, c)
    speed = gaussian_filter1d(np.linalg.norm(np.gradient(joints, axis=0), axis=-1).mean(-1), 1.0, mode="nearest")
    return MotionTrack(seq.name, seq.style, kp, cf, speed, seq.fps, seq.start_s)


# --- signals on the common grid ------------------------------------------------------------


def _zscore(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float64)
    return (x - x.mean()) / (x.std() + 1e-12)


def _impulses(times: np.ndarray, n: int, sigma: float) -> np.ndarray:
    x = np.zeros(n)
    idx = np.round(np.asarray(times) * GRID_HZ).astype(int)
    np.add.at(x, idx[(idx >= 0) & (idx < n)], 1.0)
    return gaussian_filter1d(x, sigma * GRID_HZ)


def music_signal(music: MusicTrack, settings: SyncSettings) -> np.ndarray:
    n = int(np.ceil(music.duration * GRID_HZ))
    if settings.music == "beats":
        return _zscore(_impulses(music.beats, n, settings.sigma))
    t = (np.arange(len(music.onset)) + 0.5) / FPS
    return _zscore(np.interp(np.arange(n) / GRID_HZ, t, music.onset))


def motion_signal(track: MotionTrack, fps: float, settings: SyncSettings, frames: tuple[int, int]) -> np.ndarray:
    """Native frames [a, b) played at ``fps`` on the grid; sample 0 = frame a."""
    a, b = frames
    n = int(np.floor((b - a - 1) / fps * GRID_HZ)) + 1
    if settings.motion == "kinetic":
        t = track.beat_times(track.base_fps) * track.base_fps / fps  # rescaled, not re-measured
        t = t[(t >= a / fps) & (t < b / fps)] - a / fps
        return _impulses(t, n, settings.sigma)
    sp = track.speed[a:b]
    sp = np.minimum(sp, np.percentile(sp, 98))
    return -np.interp(np.arange(n) / GRID_HZ * fps, np.arange(len(sp)), sp)


def _correlate(motion: np.ndarray, music: np.ndarray, min_offset: float) -> tuple[np.ndarray, np.ndarray]:
    """(lags in s, mean of z(motion) * music over the motion) for every start of the motion
    from ``min_offset`` s to the song's end; the music is zero (its mean) outside the song."""
    m = _zscore(motion) if motion.std() > 0 else np.zeros_like(motion)
    pad_l = max(0, int(np.ceil(-min_offset * GRID_HZ)))
    padded = np.concatenate([np.zeros(pad_l), music, np.zeros(len(m))])
    c = fftconvolve(padded, m[::-1], mode="valid") / len(m)
    return (np.arange(len(c)) - pad_l) / GRID_HZ, c


# --- estimation ----------------------------------------------------------------------------


def estimate(
    track: MotionTrack,
    music: MusicTrack,
    settings: SyncSettings = SyncSettings(),
    frames: tuple[int, int] | None = None,
) -> SyncEstimate:
    """The (offset of frame 0, fps) whose alignment of the frames ``frames`` (default all)
    with the music correlates best. The dance must end at most 2 s after the song."""
    a, b = frames or (0, track.frames)
    if b - a < 4:
        raise ValueError(f"{track.name}: too few frames to align ({b - a})")
    mus = music_signal(music, settings)

    def search(rates):
        best = None
        for f in rates:
            lags, c = _correlate(motion_signal(track, f, settings, (a, b)), mus, settings.min_offset)
            offsets = lags - a / f
            ok = (offsets >= settings.min_offset) & (offsets + track.frames / f <= music.duration + 2.0)
            if not ok.any():
                continue
            c = np.where(ok, c, -np.inf)
            i = int(np.argmax(c))
            if best is None or c[i] > best[0]:
                best = (float(c[i]), float(f), offsets, c, i)
        if best is None:
            raise ValueError(f"{track.name}: the dance does not fit in the song at any rate tried")
        return best

    coarse = track.base_fps * np.exp(np.linspace(-settings.fps_span, settings.fps_span, settings.fps_steps))
    _, f, *_ = search(coarse)
    score, f, offsets, c, i = search(
        f * np.exp(np.linspace(-settings.refine_span, settings.refine_span, settings.refine_steps))
    )
    away = np.abs(offsets - offsets[i]) >= 0.5 * music.beat_period
    second = float(c[away].max()) if away.any() and np.isfinite(c[away]).any() else -np.inf
    conf = score / second if second > 0 else float("inf")
    return SyncEstimate(
        track.name, track.style, float(offsets[i]), f, score, min(conf, 1e6), track.base_fps, track.config_offset_s
    )


def bas_at(
    track: MotionTrack,
    music: MusicTrack,
    fps: float,
    offset: float,
    part: tuple[float, float] = (0.0, 1.0),
    shift: float = 0.0,
    over: str = "music",
) -> float:
    """BAS (sigma 0.1 s) of the dance played at ``fps`` from song time ``offset``, over the
    music beats under the fraction ``part`` of the dance (and its dance beats), the dance
    moved by ``shift`` s (the control). NaN when that stretch has no beat to average over."""
    dur = track.frames / fps
    t0, t1 = part[0] * dur, part[1] * dur
    db = track.beat_times(fps)
    db = db[(db >= t0) & (db < t1)] + offset + shift
    mb = music.beats[(music.beats >= offset + t0) & (music.beats < offset + t1)]
    return beat_align_score(mb, db, 0.1, over=over)


def beat_ceiling(track: MotionTrack, music: MusicTrack, fps: float, offset: float) -> float:
    """The highest BAS over music beats this dance could reach at this alignment: every one of
    its dance beats on a music beat (dance beats / music beats under the dance, at most 1)."""
    mb = music.beats[(music.beats >= offset) & (music.beats < offset + track.frames / fps)]
    return min(1.0, len(track.beat_times(fps)) / len(mb)) if len(mb) else float("nan")


def judge_sequence(
    track: MotionTrack,
    music: MusicTrack,
    settings: SyncSettings = SyncSettings(),
    wrong_music: list[MusicTrack] = (),
    n_random: int = 50,
    seed: int = 0,
) -> dict:
    """Every number of the protocol (module doc) for one sequence; BAS over music beats."""
    rng = np.random.default_rng(seed)
    half = 0.5 * music.beat_period
    est = estimate(track, music, settings)
    cut = track.frames // 2
    early = estimate(track, music, settings, frames=(0, cut))
    later = (cut / track.frames, 1.0)

    def randoms(fps, part):
        hi = max(music.duration - track.frames / fps, 1.0)
        return np.array([bas_at(track, music, fps, o, part) for o in rng.uniform(0.0, hi, n_random)])

    rnd_all, rnd_later = randoms(est.fps, (0.0, 1.0)), randoms(early.fps, later)
    out = {
        "name": track.name,
        "style": track.style,
        "fps": est.fps,
        "offset_s": est.offset_s,
        "confidence": est.confidence,
        "estimated": bas_at(track, music, est.fps, est.offset_s),
        "shifted": bas_at(track, music, est.fps, est.offset_s, shift=half),
        "config": bas_at(track, music, track.base_fps, track.config_offset_s),
        "ceiling": beat_ceiling(track, music, est.fps, est.offset_s),
        "random_mean": float(np.nanmean(rnd_all)),
        "random_p95": float(np.nanpercentile(rnd_all, 95)),
        "later_estimated": bas_at(track, music, early.fps, early.offset_s, later),
        "later_shifted": bas_at(track, music, early.fps, early.offset_s, later, shift=half),
        "later_random_mean": float(np.nanmean(rnd_later)),
        "later_offset_change_s": early.offset_s - est.offset_s,
    }
    wrong = []
    for other in wrong_music:
        try:
            w = estimate(track, other, settings)
        except ValueError:  # the dance does not fit in that song
            continue
        wrong.append(bas_at(track, other, w.fps, w.offset_s))
    out["wrong_song"] = float(np.nanmean(wrong)) if wrong else float("nan")
    return out


# --- every sequence, cached -------------------------------------------------------------------


def _stamp(folder: Path) -> list:
    return [
        [p, st.st_size, st.st_mtime_ns]
        for p in ("skeletons.json", "config.json", "audio.mp3")
        for st in [(folder / p).stat()]
    ]


def _read_cache(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    if not isinstance(data, dict) or data.get("format") != CACHE_FORMAT or not isinstance(data.get("entries"), dict):
        return {}
    return data["entries"]


def estimate_ballroom_sync(
    root: str | os.PathLike,
    cache_dir: str | os.PathLike | None = None,
    settings: SyncSettings = SyncSettings(),
    names: list[str] | None = None,
    progress: bool = False,
) -> dict[str, SyncEstimate]:
    """name -> ``SyncEstimate`` for every sequence under ``root`` (or those in ``names``).
    With ``cache_dir`` the estimates are kept in ``cache_dir/ballroom_sync.json``, reused
    while the sequence's files and the settings are unchanged (~3 s a sequence otherwise)."""
    seqs = [s for s in ballroom_index(root) if names is None or s.name in names]
    path = Path(cache_dir) / CACHE_NAME if cache_dir is not None else None
    entries = _read_cache(path) if path is not None else {}
    out, changed = {}, False
    for seq in seqs:
        stamp, e = _stamp(seq.folder), entries.get(seq.name)
        if isinstance(e, dict) and e.get("stamp") == stamp and e.get("settings") == settings.key():
            try:
                out[seq.name] = SyncEstimate.from_json(e["estimate"])
                continue
            except (KeyError, TypeError):
                pass
        out[seq.name] = estimate(motion_track(seq), music_track(seq.folder / "audio.mp3"), settings)
        entries[seq.name] = {"stamp": stamp, "settings": settings.key(), "estimate": out[seq.name].to_json()}
        changed = True
        if progress:
            e = out[seq.name]
            print(f"{seq.name}: offset {e.offset_s:.2f} s, {e.fps:.3f} fps, confidence {e.confidence:.2f}", flush=True)
    if path is not None and changed:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
            tmp.write_text(json.dumps({"format": CACHE_FORMAT, "entries": entries}, indent=1))
            os.replace(tmp, path)
        except OSError as err:
            raise InputError(path, f"cannot write the sync cache ({err.strerror or err})") from None
    return out


__all__ = [
    "GRID_HZ",
    "MotionTrack",
    "MusicTrack",
    "SyncEstimate",
    "SyncSettings",
    "bas_at",
    "beat_ceiling",
    "estimate",
    "estimate_ballroom_sync",
    "judge_sequence",
    "motion_signal",
    "motion_track",
    "music_signal",
    "music_track",
]
