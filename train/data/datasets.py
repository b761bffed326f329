"""Music-to-dance training data: one record type, ``DanceClip``, and loaders that all give
lists of them at the project fps (synthetic set, ballroom mocap, AIST++, OpenPose + audio
folders). Fixed-length training windows with augmentation live in ``train.data.windows``."""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from generator.contract import skeleton
from generator.contract.constants import FPS, HOP_LENGTH, N_FEATURES, SAMPLE_RATE
from generator.contract.errors import InputError
from train.data.mocap import NOMINAL_FPS, from_ballroom_mocap
from generator.music import load_features, load_music, music_features, music_from_array
from generator.contract.poses import PoseSequence

from train.data import pkl_reader

AUDIO_SUFFIXES = (".wav", ".flac", ".ogg", ".mp3", ".m4a", ".aac")
MIN_CLIP_FRAMES = FPS  # shorter clips (after alignment) are of no use for training


@dataclass
class DanceClip:
    features: np.ndarray  # (T, 36) float32 music features at FPS, row t = [t/FPS, (t+1)/FPS)
    poses: PoseSequence  # T frames at FPS, aligned with the features frame by frame
    style: str
    song: str

    def __post_init__(self):
        self.features = np.asarray(self.features, np.float32)
        if self.features.ndim != 2 or self.features.shape[1] != N_FEATURES:
            raise ValueError(f"features must be (T, {N_FEATURES}), got {self.features.shape}")
        if len(self.features) != len(self.poses) or abs(self.poses.fps - FPS) > 1e-6:
            raise ValueError(
                f"features ({len(self.features)}) and poses ({len(self.poses)} at "
                f"{self.poses.fps} fps) must be aligned at {FPS} fps"
            )

    def __len__(self) -> int:
        return len(self.features)


def aligned_clip(features: np.ndarray, poses: PoseSequence, style: str, song: str, fill_gap: int = 10) -> DanceClip:
    """Resample ``poses`` to FPS (pose frame 0 = feature frame 0), fill short gaps and cut
    both to their common length."""
    if abs(poses.fps - FPS) > 1e-6:
        poses = poses.resample(FPS)
    poses = poses.fill_gaps(fill_gap) if fill_gap > 0 else poses
    n = min(len(features), len(poses))
    poses = poses.slice(0, n)
    poses.style = style
    return DanceClip(np.asarray(features[:n], np.float32), poses, style, song)


def _split_of(key: str, test_fraction: float, seed: int) -> float:
    """A stable pseudo-random number in [0, 1) for a key (no global RNG involved)."""
    h = hashlib.sha1(f"{seed}:{key}".encode()).hexdigest()
    return int(h[:12], 16) / float(1 << 48)


def stratified_split(keys: list[str], groups: list[str], test_fraction: float = 0.2, seed: int = 0) -> dict[str, str]:
    """key -> "train" | "test": per group, the ``round(n * test_fraction)`` keys (at least one
    when the group has two or more) of lowest hash go to test. Deterministic."""
    out: dict[str, str] = {}
    for g in sorted(set(groups)):
        members = sorted({k for k, gg in zip(keys, groups) if gg == g}, key=lambda k: _split_of(k, test_fraction, seed))
        n_test = int(round(len(members) * test_fraction))
        n_test = max(n_test, 1) if len(members) >= 2 else 0
        for i, k in enumerate(members):
            out[k] = "test" if i < n_test else "train"
    return out


def _check_split(split: str | None, allowed: tuple[str, ...]) -> None:
    if split not in allowed:
        raise ValueError(f"split must be one of {allowed}, got {split!r}")


def _segment_features(music, start_s: float, n_frames: int) -> np.ndarray:
    """Features of ``n_frames`` video frames of the song from ``start_s`` seconds on (fewer
    if the song ends first); feature frame k covers start_s + [k, k+1)/FPS."""
    a = int(round(start_s * SAMPLE_RATE))
    seg = music.samples[a : a + n_frames * HOP_LENGTH]
    if len(seg) < HOP_LENGTH:
        raise InputError(music.source, f"song ends before the dance starts ({start_s:.2f} s)")
    return music_features(music_from_array(seg, SAMPLE_RATE, music.source, min_seconds=0.0))


# --- the synthetic set ----------------------------------------------------------------


def read_synthetic_index(root: str | os.PathLike) -> tuple[Path, dict]:
    """(root, the checked ``index.json``) of a ``dance2video-train synth`` / ``corpus`` set."""
    root = Path(root)
    index_path = root / "index.json"
    try:
        index = json.loads(index_path.read_text())
        items = index["items"]
    except (OSError, ValueError, KeyError, TypeError, RecursionError) as err:
        raise InputError(index_path, f"not a synthetic data-set index ({type(err).__name__}: {err})") from None
    required = ("split", "features", "dance", "style", "song")
    if not isinstance(items, list) or not all(
        isinstance(it, dict) and all(isinstance(it.get(k), str) for k in required) for it in items
    ):
        raise InputError(index_path, f"index items must be a list of objects with string {', '.join(required)}")
    if index.get("kind") != "dance2video-synth":
        raise InputError(index_path, f"index kind is {index.get('kind')!r}, expected 'dance2video-synth'")
    return root, index


def load_synthetic(root: str | os.PathLike, split: str | None = "train") -> list[DanceClip]:
    """Clips of a ``dance2video-train synth`` folder; ``split`` "train", "val" or None (all)."""
    _check_split(split, ("train", "val", None))
    root, index = read_synthetic_index(root)
    items = index["items"]
    clips = []
    for item in items:
        if split is not None and item.get("split") != split:
            continue
        features = load_features(root / item["features"])
        poses = PoseSequence.load(root / item["dance"])
        clips.append(aligned_clip(features, poses, item["style"], item["song"], fill_gap=0))
    return clips


def synthetic_foot_slide(root: str | os.PathLike) -> dict[str, float] | None:
    """The set's per-style foot-slide speeds (``index.json`` "foot_slide", written by the
    real teacher), or None when the set names none."""
    index_path = Path(root) / "index.json"
    if not index_path.is_file():  # clips handed over in memory, or a folder without an index
        return None
    try:
        table = json.loads(index_path.read_text()).get("foot_slide")
    except (OSError, ValueError, AttributeError, RecursionError) as err:
        raise InputError(index_path, f"not a synthetic data-set index ({type(err).__name__}: {err})") from None
    if table is None:
        return None
    if not isinstance(table, dict) or not all(
        isinstance(k, str) and isinstance(v, (int, float)) and 0.0 <= v <= 10.0 for k, v in table.items()
    ):
        raise InputError(index_path, "foot_slide must map style names to speeds 0..10")
    return {k: float(v) for k, v in table.items()}


# --- the ballroom mocap set (Tang et al. 2018) ---------------------------------------

BALLROOM_STYLES = {"C": "cha-cha", "R": "rumba", "W": "waltz"}
# Frame rates, measured (see the data helper's report): a config span this many times the
# skeleton's frame count means the skeleton was stored at a lower rate than the song frames.
# Waltz (span 4.0-4.5x the frames): every sequence's dominant motion period is 12.1 frames;
# for 16 of the 19 songs whose beat tracks at 84-88 BPM that is one bar (3 beats) at 5.6-5.9
# fps, within 2 % of the span-implied rate for 13 of them (25 and 6.25 fps fit no peak), so
# the waltz rate is frames * 25 / span. Cha-cha and rumba (0.86-1.78x) keep the nominal
# 25 fps: their motion carries a modulation of exactly 25 frames (per-second processing at
# 25 fps), and the span-implied rates (14-29 fps) fit the motion's periodicity no better.
SUBSAMPLED_SPAN_RATIO = 2.5


@dataclass
class BallroomSequence:
    name: str  # folder name, e.g. DANCE_W_12
    style: str  # cha-cha | rumba | waltz
    frames: int  # skeleton frames
    fps: float  # skeleton frame rate used (see SUBSAMPLED_SPAN_RATIO)
    start_s: float  # song time of skeleton frame 0: config start_position / 25
    span_ratio: float  # config span (song frames) / skeleton frames
    folder: Path

    @property
    def duration(self) -> float:
        return self.frames / self.fps


def ballroom_index(root: str | os.PathLike) -> list[BallroomSequence]:
    """Every ``DANCE_<C|R|W>_<n>`` folder under ``root`` with its timing (reads the JSON only)."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(root, "ballroom data folder not found")
    out = []
    for folder in sorted(root.iterdir()):
        m = re.fullmatch(r"DANCE_([CRWT])_\d+", folder.name)
        if not m or m.group(1) not in BALLROOM_STYLES or not (folder / "skeletons.json").is_file():
            continue
        try:
            cfg = json.loads((folder / "config.json").read_text())
            start, end = float(cfg["start_position"]), float(cfg["end_position"])
            frames = _skeleton_length(folder / "skeletons.json")
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise InputError(folder, f"unreadable ballroom sequence ({type(err).__name__}: {err})") from None
        ratio = (end - start) / max(frames, 1)
        fps = frames * NOMINAL_FPS / (end - start) if ratio > SUBSAMPLED_SPAN_RATIO else NOMINAL_FPS
        out.append(
            BallroomSequence(folder.name, BALLROOM_STYLES[m.group(1)], frames, fps, start / NOMINAL_FPS, ratio, folder)
        )
    if not out:
        raise InputError(root, "no DANCE_* sequences with skeletons.json found")
    return out


def _skeleton_length(path: Path) -> int:
    """The "length" field, read from the file's head when it comes first (it does in this
    set: parsing 37 files of ~3 MB just for it takes seconds), else from the whole file."""
    with open(path, "rb") as fh:
        m = re.match(rb'\s*\{\s*"length"\s*:\s*(\d+)\s*,', fh.read(64))
    return int(m.group(1)) if m else int(json.loads(path.read_text())["length"])


def read_ballroom_skeletons(folder: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """(skeletons (T, 23, 3), center (T, 3)) of one sequence folder."""
    path = Path(folder) / "skeletons.json"
    try:
        data = json.loads(path.read_text())
        s = np.asarray(data["skeletons"], np.float64)
        c = np.asarray(data["center"], np.float64)
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise InputError(path, f"unreadable skeletons ({type(err).__name__}: {err})") from None
    if s.ndim != 3 or s.shape[1:] != (23, 3) or c.shape != (len(s), 3):
        raise InputError(path, f"expected skeletons (T, 23, 3) and center (T, 3), got {s.shape}, {c.shape}")
    return s, c


def load_ballroom(
    root: str | os.PathLike,
    split: str | None = "train",
    names: list[str] | None = None,
    size: tuple[int, int] = (256, 256),
    view: str | float = "front",
    travel: float = 1.0,
    test_fraction: float = 0.2,
    seed: int = 0,
    cache_dir: str | os.PathLike | None = None,
) -> list[DanceClip]:
    """Ballroom clips at FPS. ``split``: "train" / "test" (song-level, stratified by style,
    deterministic in ``seed``) or None for all; ``names`` restricts to those folders.

    Alignment: skeleton frame 0 is placed at config start_position / 25 s of the song. On
    these data that offset is unverified: motion/music correlation at it is no higher than at
    random offsets, for any frame rate tried (see ``ballroom_index`` for the rates). Use the set
    for style and motion, not as ground truth of beat alignment. ``cache_dir`` keeps the
    computed music features between runs.
    """
    _check_split(split, ("train", "test", None))
    seqs = ballroom_index(root)
    splits = stratified_split([s.name for s in seqs], [s.style for s in seqs], test_fraction, seed)
    clips = []
    for seq in seqs:
        if (names is not None and seq.name not in names) or (split is not None and splits[seq.name] != split):
            continue
        s, c = read_ballroom_skeletons(seq.folder)
        kp, cf = from_ballroom_mocap(s, size, view=view, center=c, travel=travel)
        meta = {
            "source": str(seq.folder),
            "dataset": "ballroom",
            "mocap_fps": seq.fps,
            "song_start_s": seq.start_s,
            "alignment": "config start_position, unverified",
        }
        poses = PoseSequence(kp, cf, seq.fps, size, seq.style, meta).resample(FPS)
        features = _cached_features(seq.folder / "audio.mp3", seq.start_s, len(poses), cache_dir)
        clips.append(aligned_clip(features, poses, seq.style, seq.name))
    return clips


def _cached_features(audio: Path, start_s: float, n: int, cache_dir) -> np.ndarray:
    if cache_dir is None:
        return _segment_features(load_music(audio), start_s, n)
    st = audio.stat()
    key = hashlib.sha1(f"{audio.resolve()}|{st.st_size}|{st.st_mtime_ns}|{start_s}|{n}".encode()).hexdigest()[:16]
    path = Path(cache_dir) / f"{audio.parent.name}-{key}.npy"
    if path.is_file():
        return np.load(path, allow_pickle=False)
    f = _segment_features(load_music(audio), start_s, n)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npy")
    np.save(tmp, f)
    os.replace(tmp, path)
    return f


# --- AIST++ ---------------------------------------------------------------------------

AIST_FPS = 60.0
AIST_SIZE = (1920, 1080)
AIST_GENRES = {
    "BR": "breaking",
    "PO": "popping",
    "LO": "locking",
    "MH": "middle_hiphop",
    "LH": "la_hiphop",
    "HO": "house",
    "WA": "waacking",
    "KR": "krump",
    "JS": "street_jazz",
    "JB": "ballet_jazz",
}
_AIST_NAME = re.compile(r"g([A-Z]{2})_s[A-Za-z]+_c[A-Za-z0-9]+_d\d+_(m[A-Z]{2}\d+)_ch\d+")

MAX_PKL_BYTES = 256 << 20  # an AIST++ keypoints2d file is a few MB


def safe_unpickle(data: bytes):
    """A dict of numpy arrays from pickle bytes, read by ``train.data.pkl_reader`` (no pickle
    machinery: only the opcodes and exact numpy names such a dict needs; all else refused)."""
    return pkl_reader.loads(data)


def _aist_keypoints(path: Path) -> np.ndarray:
    try:
        if path.stat().st_size > MAX_PKL_BYTES:
            raise InputError(path, f"AIST++ pickle is larger than {MAX_PKL_BYTES >> 20} MB")
        obj = safe_unpickle(path.read_bytes())
        kp = obj["keypoints2d"]
        if not isinstance(kp, np.ndarray) or kp.dtype.kind not in "iuf":
            raise TypeError(f"keypoints2d is a {type(kp).__name__}, not a numeric array")
        kp = kp.astype(np.float32)
    except (
        OSError,
        pickle.UnpicklingError,
        KeyError,
        TypeError,
        ValueError,
        EOFError,
        AttributeError,
        IndexError,
        LookupError,
        RecursionError,
    ) as err:
        raise InputError(path, f"not an AIST++ keypoints2d pickle ({type(err).__name__}: {err})") from None
    if kp.ndim != 4 or kp.shape[2:] != (17, 3):
        raise InputError(path, f"keypoints2d must be (views, T, 17, 3), got {kp.shape}")
    return kp


def load_aist(
    root: str | os.PathLike,
    split: str | None = "train",
    view: int = 0,
    music_dir: str | os.PathLike | None = None,
    test_fraction: float = 0.2,
    seed: int = 0,
    names: list[str] | None = None,
) -> list[DanceClip]:
    """AIST++ 2D keypoints (COCO-17 at 60 fps, camera ``view``) with their music, at FPS.

    Layout: ROOT/keypoints2d/<seq>.pkl, music in ``music_dir`` or ROOT/wav/<music id>.wav,
    optional ROOT/splits/crossmodal_{train,val,test}.txt and ROOT/ignore_list.txt (or the
    same files directly in ROOT). Without split files the split is by music id, stratified
    by genre (as AIST++'s own cross-modal split keeps songs apart). Genre code -> style.
    """
    _check_split(split, ("train", "val", "test", None))
    root = Path(root)
    kp_dir = root / "keypoints2d"
    music_dir = Path(music_dir) if music_dir is not None else root / "wav"
    if not kp_dir.is_dir():
        raise InputError(kp_dir, "AIST++ keypoints2d folder not found")

    def listed(fname):
        for p in (root / "splits" / fname, root / fname):
            if p.is_file():
                return {ln.strip() for ln in p.read_text().splitlines() if ln.strip()}
        return None

    ignore = listed("ignore_list.txt") or set()
    seqs = []
    for path in sorted(kp_dir.glob("*.pkl")):
        m = _AIST_NAME.fullmatch(path.stem)
        if m and path.stem not in ignore and (names is None or path.stem in names):
            seqs.append((path, AIST_GENRES.get(m.group(1), m.group(1).lower()), m.group(2)))
    if split is not None:
        wanted = listed(f"crossmodal_{split}.txt")
        if wanted is not None:
            seqs = [s for s in seqs if s[0].stem in wanted]
        else:
            if split == "val":
                raise InputError(root, "no splits/crossmodal_val.txt; use split 'train' or 'test'")
            sp = stratified_split([s[2] for s in seqs], [s[2][1:3] for s in seqs], test_fraction, seed)
            seqs = [s for s in seqs if sp[s[2]] == split]
    clips, features_of = [], {}
    for path, style, music_id in seqs:
        kp = _aist_keypoints(path)
        if not 0 <= view < kp.shape[0]:
            raise InputError(path, f"view {view} out of range: the file has {kp.shape[0]} views")
        k21, c21 = skeleton.from_coco17(kp[view])
        poses = PoseSequence(
            k21, c21, AIST_FPS, AIST_SIZE, style, {"source": str(path), "dataset": "aist++", "view": view}
        )
        if music_id not in features_of:
            audio = _find_audio(music_dir, music_id)
            features_of[music_id] = music_features(load_music(audio))
        clip = aligned_clip(features_of[music_id], poses, style, music_id)
        if len(clip) >= MIN_CLIP_FRAMES:
            clips.append(clip)
    return clips


def _find_audio(folder: Path, stem: str | None = None) -> Path:
    found = [p for p in sorted(folder.glob("*" if stem is None else f"{stem}.*")) if p.suffix.lower() in AUDIO_SUFFIXES]
    if not found:
        raise InputError(folder / (stem or ""), "no audio file (wav, flac, ogg, mp3, m4a) found")
    return found[0]


# --- folders of OpenPose JSON + audio ---------------------------------------------------


def load_openpose_folder(root: str | os.PathLike, default_style: str = "unknown") -> list[DanceClip]:
    """One clip per ROOT/<clip>/ holding an audio file, a folder of OpenPose BODY_25 JSON
    frames (any sub-folder with *.json) and optionally ``style.txt`` (one line) and
    ``meta.json`` {"fps": ..., "size": [w, h], "style": ...}. Pose frame 0 = audio time 0."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(root, "OpenPose data folder not found")
    clips = []
    for folder in sorted(p for p in root.iterdir() if p.is_dir()):
        json_dirs = sorted(d for d in folder.iterdir() if d.is_dir() and any(d.glob("*.json")))
        if not json_dirs:
            continue
        meta = {}
        if (folder / "meta.json").is_file():
            try:
                meta = json.loads((folder / "meta.json").read_text())
            except ValueError as err:
                raise InputError(folder / "meta.json", f"not valid JSON ({err})") from None
        style = meta.get("style", default_style)
        if (folder / "style.txt").is_file():
            style = (folder / "style.txt").read_text().strip() or style
        size = tuple(meta["size"]) if "size" in meta else None
        poses = PoseSequence.from_openpose_json(json_dirs[0], fps=float(meta.get("fps", FPS)), size=size)
        features = music_features(load_music(_find_audio(folder)))
        clip = aligned_clip(features, poses, style, folder.name)
        if len(clip) >= MIN_CLIP_FRAMES:
            clips.append(clip)
    if not clips:
        raise InputError(root, "no <clip>/ folder with OpenPose JSON frames and audio found")
    return clips
