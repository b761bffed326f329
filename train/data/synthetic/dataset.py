"""Writing the synthetic world to disk: the music-to-dance set and a dancer folder.

Layout (see notes and ARCHITECTURE.md): DIR/index.json, songs/*.wav + *.beats.json,
features/*.npz, dances/<song>_<style>.npz, dancer/{frames, masks, poses.npz,
background.png, meta.json}. The whole folder is built under a temporary name and renamed
when complete.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from generator.contract.constants import FPS
from generator.contract.errors import InputError
from generator.contract.files import atomic_path
from generator.music import music_features, save_features
from generator.contract.poses import PoseSequence
from train.data.synthetic.appearance import APPEARANCES, DEFAULT_APPEARANCE, background, get_appearance
from train.data.synthetic.body import FLOOR_FRACTION, forward
from train.data.synthetic.choreography import choreograph, choreograph_params
from train.data.synthetic.dancer import draw_dancer
from train.data.synthetic.moves import STYLES
from train.data.synthetic.music import make_song

KIND, VERSION = "dance2video-synth", 1
PNG = [cv2.IMWRITE_PNG_COMPRESSION, 3]


@dataclass
class SynthConfig:
    songs: int = 24
    seconds: float = 30.0
    dancer_frames: int = 1500
    dancer: str = DEFAULT_APPEARANCE
    seed: int = 0
    size: int = 256
    val_fraction: float = 1 / 6
    style_seconds: float = 10.0  # the dancer folder changes style this often

    def check(self) -> None:
        if self.songs < 0 or self.dancer_frames < 0:
            raise InputError(None, "--songs and --dancer-frames must be 0 or more")
        if self.songs == 0 and self.dancer_frames == 0:
            raise InputError(None, "nothing to make: --songs and --dancer-frames are both 0")
        if self.songs and not 2.0 <= self.seconds <= 600:
            raise InputError(None, f"--seconds must be between 2 and 600, got {self.seconds:g}")
        if self.dancer not in APPEARANCES:
            raise InputError(None, f"unknown dancer {self.dancer!r}; known: {', '.join(APPEARANCES)}")
        if not 32 <= self.size <= 2048:
            raise InputError(None, f"--size must be between 32 and 2048, got {self.size}")


def song_seed(seed: int, index: int) -> int:
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0])


def write_song_set(root: Path, cfg: SynthConfig, tick=lambda n=1: None) -> list[dict]:
    """Songs, features and one dance per style per song; returns the index items."""
    for sub in ("songs", "features", "dances"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    import soundfile as sf

    n_val = int(round(cfg.songs * cfg.val_fraction)) if cfg.songs >= 2 else 0
    n_val = min(max(n_val, 1 if cfg.songs >= 2 else 0), cfg.songs - 1) if cfg.songs else 0
    items = []
    size = (cfg.size, cfg.size)
    for i in range(cfg.songs):
        name = f"song{i:03d}"
        seed = song_seed(cfg.seed, i)
        song = make_song(seed, cfg.seconds)
        sf.write(str(root / "songs" / f"{name}.wav"), song.samples, song.sample_rate, subtype="PCM_16")
        (root / "songs" / f"{name}.beats.json").write_text(json.dumps(song.beats_json()))
        music = song.music(source=f"songs/{name}.wav")
        features = music_features(music)
        save_features(root / "features" / f"{name}.npz", features, music)
        tick()
        split = "val" if i >= cfg.songs - n_val else "train"
        for s, style in enumerate(STYLES):
            dance = choreograph(features, style, seed=song_seed(seed, s + 1), size=size)
            dance.meta.update({"song": name, "split": split})
            dance.save(root / "dances" / f"{name}_{style}.npz")
            items.append(
                {
                    "song": name,
                    "style": style,
                    "split": split,
                    "audio": f"songs/{name}.wav",
                    "features": f"features/{name}.npz",
                    "dance": f"dances/{name}_{style}.npz",
                    "beats": f"songs/{name}.beats.json",
                    "tempo": round(song.tempo, 3),
                }
            )
            tick()
    return items


def dancer_poses(cfg: SynthConfig) -> tuple[PoseSequence, list]:
    """Poses for the dancer folder: the appearance's own body dancing a song of its own,
    changing style every ``style_seconds`` with a short blend between styles."""
    appearance = get_appearance(cfg.dancer)
    body = appearance.body()
    size = (cfg.size, cfg.size)
    seconds = max(2.0, cfg.dancer_frames / FPS + 0.1)
    song = make_song(song_seed(cfg.seed, 10_000), seconds)
    features = music_features(song.music())[: cfg.dancer_frames]
    per_style = {
        style: choreograph_params(features, style, song_seed(cfg.seed, 10_001 + k), size, body)[0]
        for k, style in enumerate(STYLES)
    }
    T = len(features)
    seg = max(1, int(cfg.style_seconds * FPS))
    which = (np.arange(T) // seg) % len(STYLES)
    weights = np.zeros((T, len(STYLES)))
    weights[np.arange(T), which] = 1.0
    blend = min(15, seg // 3)
    if blend > 1:  # crossfade the pose parameters so the style changes smoothly
        from scipy.ndimage import uniform_filter1d

        weights = uniform_filter1d(weights, size=blend, axis=0, mode="nearest")
    params = sum(weights[:, [k]] * per_style[s] for k, s in enumerate(STYLES))
    kp = forward(params, body, size)
    segments = [[int(a), min(T, int(a) + seg), STYLES[(a // seg) % len(STYLES)]] for a in range(0, T, seg)]
    meta = {
        "generator": "synthetic dancer folder",
        "appearance": appearance.name,
        "body": asdict(body),
        "styles": segments,
    }
    return PoseSequence(kp, np.ones(kp.shape[:2], np.float32), FPS, size, None, meta), song


def write_dancer_folder(folder: Path, cfg: SynthConfig, tick=lambda n=1: None) -> dict:
    appearance = get_appearance(cfg.dancer)
    poses, song = dancer_poses(cfg)
    (folder / "frames").mkdir(parents=True)
    (folder / "masks").mkdir()
    size = poses.size
    for t, (kp, cf) in enumerate(zip(poses.keypoints, poses.confidence)):
        image, mask = draw_dancer(kp, cf, appearance, size, return_mask=True)
        cv2.imwrite(str(folder / "frames" / f"{t:06d}.png"), image[..., ::-1], PNG)
        cv2.imwrite(str(folder / "masks" / f"{t:06d}.png"), mask, PNG)
        tick()
    cv2.imwrite(str(folder / "background.png"), np.ascontiguousarray(background(appearance, size)[..., ::-1]), PNG)
    poses.save(folder / "poses.npz")
    meta = {
        "source": "synthetic",
        "fps": FPS,
        "crop_box": [0, 0, size[0], size[1]],
        "size": list(size),
        "frames": len(poses),
        "appearance": appearance.name,
        "floor_y": FLOOR_FRACTION * size[1],
        "masks": "masks/ hold the person mask (0..255, anti-aliased) of each frame",
        "styles": poses.meta["styles"],
        "song_seed": song.seed,
        "tempo": song.tempo,
    }
    (folder / "meta.json").write_text(json.dumps(meta, indent=1))
    return meta


def make_synthetic_set(out: str | Path, cfg: SynthConfig, progress: bool = True) -> dict:
    """Write the whole set to ``out`` (atomically); returns the index."""
    cfg.check()
    out = Path(out)
    if out.exists() and not (out / "index.json").is_file() and (not out.is_dir() or any(out.iterdir())):
        raise InputError(out, "exists and is not an earlier synthetic set; choose a new folder")
    from tqdm import tqdm

    total = cfg.songs * (1 + len(STYLES)) + cfg.dancer_frames
    with tqdm(total=total, desc="synth", unit="step", disable=not progress) as bar, atomic_path(out, suffix="") as tmp:
        tmp.mkdir()
        items = write_song_set(tmp, cfg, bar.update) if cfg.songs else []
        dancer = write_dancer_folder(tmp / "dancer", cfg, bar.update) if cfg.dancer_frames else None
        index = {
            "kind": KIND,
            "version": VERSION,
            "fps": FPS,
            "styles": list(STYLES),
            "items": items,
            "config": asdict(cfg),
            "dancer": "dancer" if dancer else None,
        }
        (tmp / "index.json").write_text(json.dumps(index, indent=1))
    return index
