"""The real-music training corpus: recorded songs from Debian game-music packages, each
danced by the rule choreographer in every style with several dancers.

``train/corpus/real_music.json`` (the manifest) lists every song: package, version, path inside
the package, licence (from the package's copyright file), length. ``build_corpus``
rebuilds the songs from apt (``apt-get download`` + ``dpkg-deb -x``; or from a folder of
.deb files already downloaded) and ``write_real_set`` writes a data set in the layout of
``dance2video-train synth`` (index.json, features/, dances/), so ``dance2video-train
generator --data DIR`` trains on it unchanged. Songs marked ``excluded`` in the manifest
(the real-song validation set of ../shared/data/music) are never copied.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from generator.contract.constants import FPS
from generator.contract.errors import InputError
from generator.contract.files import atomic_path
from generator.music import load_music, music_features, save_features, tempo_and_beats
from train.data.synthetic.choreography import choreograph
from train.data.synthetic.moves import STYLES

MANIFEST = Path(__file__).with_name("real_music.json")
KIND = "dance2video-synth"  # the data-set index kind the generator trainer reads
VERSION = 1


def read_manifest(path: str | Path = MANIFEST) -> dict:
    path = Path(path)
    try:
        manifest = json.loads(path.read_text())
        songs = manifest["songs"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise InputError(path, f"not a real-music manifest ({type(err).__name__}: {err})") from None
    if manifest.get("kind") != "dance2video-real-music" or not isinstance(songs, list):
        raise InputError(path, "not a real-music manifest (kind 'dance2video-real-music' with a song list)")
    return manifest


def training_songs(manifest: dict) -> list[dict]:
    return [s for s in manifest["songs"] if not s.get("excluded")]


def _extract_packages(packages: list[str], debs: Path | None, work: Path) -> dict[str, Path]:
    """package -> folder it was unpacked into; downloads with apt-get when no .deb is given."""
    out = {}
    for package in packages:
        deb = next(iter(sorted(debs.glob(f"{package}_*.deb"))), None) if debs else None
        if deb is None:
            try:
                subprocess.run(
                    ["apt-get", "download", package],
                    cwd=work,
                    check=True,
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.PIPE,
                    text=True,
                )
            except (OSError, subprocess.CalledProcessError) as err:
                detail = getattr(err, "stderr", "") or str(err)
                raise InputError(package, f"apt-get download failed: {detail.strip().splitlines()[-1:]}") from None
            deb = next(iter(sorted(work.glob(f"{package}_*.deb"))))
        target = work / package
        subprocess.run(["dpkg-deb", "-x", str(deb), str(target)], check=True)
        out[package] = target
    return out


def build_corpus(
    out: str | Path, debs: str | Path | None = None, manifest_path: str | Path = MANIFEST, log=print
) -> dict:
    """Copy every training song of the manifest into ``out/songs/ID.ogg`` (atomically) and
    write ``out/corpus.json`` with each song's measured length and estimated tempo."""
    manifest = read_manifest(manifest_path)
    songs = training_songs(manifest)
    out = Path(out)
    if out.exists():
        raise InputError(out, "exists; choose a new folder for the corpus")
    debs = Path(debs) if debs else None
    with tempfile.TemporaryDirectory(prefix="d2v-corpus-") as tmp, atomic_path(out, suffix="") as dst:
        unpacked = _extract_packages(sorted({s["package"] for s in songs}), debs, Path(tmp))
        (dst / "songs").mkdir(parents=True)
        rows = []
        for song in songs:
            src = unpacked[song["package"]] / song["file"]
            if not src.is_file():
                raise InputError(src, f"listed in the manifest for {song['package']} but not in the package")
            target = dst / "songs" / f"{song['id']}{src.suffix}"
            shutil.copyfile(src, target)
            music = load_music(target)
            tempo, _ = tempo_and_beats(music)
            rows.append(
                {
                    **song,
                    "audio": f"songs/{target.name}",
                    "seconds": round(music.duration, 2),
                    "tempo": round(float(tempo), 2),
                }
            )
            log(f"{song['id']}: {music.duration:.1f} s, ~{tempo:.0f} BPM ({song['licence']})")
        index = {
            "kind": "dance2video-real-music-corpus",
            "version": VERSION,
            "songs": rows,
            "minutes": round(sum(r["seconds"] for r in rows) / 60, 1),
        }
        (dst / "corpus.json").write_text(json.dumps(index, indent=1))
    return index


def _is_val(song_id: str, val_fraction: float) -> bool:
    h = int(hashlib.sha1(f"real-music:{song_id}".encode()).hexdigest()[:12], 16) / float(1 << 48)
    return h < val_fraction


def _rule_dancer(features, style, seed, size):
    return choreograph(features, style, seed=seed, size=(size, size))


def write_real_set(
    corpus: str | Path,
    out: str | Path,
    seeds: int = 2,
    val_fraction: float = 0.08,
    size: int = 256,
    max_seconds: float = 240.0,
    teacher: str = "real",
    motion_root: str | Path | None = None,
    motions: list | None = None,
    graph=None,
    log=print,
) -> dict:
    """Features of every corpus song and ``seeds`` dances per style, as a data set for
    ``dance2video-train generator``. Songs longer than ``max_seconds`` are cut (their rest
    adds little but time).

    ``teacher`` "real": the dances are walks through real dancers' clips retimed onto the
    song's beats (``train.corpus.motion_graph``, clips from ``train.data.real_motion`` under
    ``motion_root``; held-out ballroom sequences never enter), and every training ballroom
    sequence is added with its own music. "rule": the rule choreographer's styles.
    ``motions``: the real clips to use instead of loading them from ``motion_root``; ``graph``:
    the teacher's ``MotionGraphConfig`` (default: its defaults)."""
    corpus = Path(corpus)
    try:
        rows = json.loads((corpus / "corpus.json").read_text())["songs"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise InputError(corpus / "corpus.json", f"not a corpus index ({type(err).__name__}: {err})") from None
    if teacher not in ("real", "rule"):
        raise ValueError(f"teacher must be 'real' or 'rule', got {teacher!r}")
    out = Path(out)
    if out.exists():
        raise InputError(out, "exists; choose a new folder")
    if teacher == "real":
        from train.corpus.motion_graph import build_pools, dance_to_music
        from train.evaluation.motion_judge import foot_slide_by_style
        from train.data.real_motion import HELD_OUT_BALLROOM, real_motion_library

        if motions is None:
            if motion_root is None:
                raise InputError(
                    None, "the real teacher needs motion_root (the folder of real_motion/ and dance_with_music/)"
                )
            motions = real_motion_library(motion_root)
        motions = [m for m in motions if m.name.split("/")[-1] not in HELD_OUT_BALLROOM]
        if not motions:
            raise InputError(motion_root, "no real motion found (see ../shared/data/real_motion)")
        pools = build_pools(motions, graph)
        styles = sorted(pools)
        dancer = lambda features, style, seed, size: dance_to_music(pools, features, style, seed, (size, size), graph)  # noqa: E731
        source = "real music (train/corpus/real_music.json) danced by real dancers' clips retimed onto its beats (train.corpus.motion_graph)"
        log(
            f"{len(motions)} real clips, styles {', '.join(styles)}: "
            + ", ".join(f"{k} {len(p.clip)} segments" for k, p in pools.items())
        )
    else:
        styles, dancer, motions = list(STYLES), _rule_dancer, []
        source = "real music (train/corpus/real_music.json) danced by the rule choreographer"
    items = []
    with atomic_path(out, suffix="") as dst:
        for sub in ("features", "dances"):
            (dst / sub).mkdir(parents=True)
        for k, row in enumerate(rows):
            music = load_music(corpus / row["audio"])
            features = music_features(music)[: int(max_seconds * FPS)]
            save_features(dst / "features" / f"{row['id']}.npz", features, music)
            split = "val" if _is_val(row["id"], val_fraction) else "train"
            for s, style in enumerate(styles):
                for seed in range(seeds):
                    dance_seed = int(np.random.SeedSequence([k, s, seed]).generate_state(1)[0])
                    dance = dancer(features, style, dance_seed, size)
                    dance.meta.update({"song": row["id"], "split": split})
                    name = f"dances/{row['id']}_{style}_{seed}.npz"
                    dance.save(dst / name)
                    items.append(
                        {
                            "song": row["id"],
                            "style": style,
                            "split": split,
                            "features": f"features/{row['id']}.npz",
                            "dance": name,
                            "seed": dance_seed,
                            "licence": row["licence"],
                            "tempo": row.get("tempo"),
                        }
                    )
            log(f"{k + 1}/{len(rows)} {row['id']} ({split})")
        items += _ballroom_items(dst, [m for m in motions if m.source == "ballroom"], size, log)
        index = {
            "kind": KIND,
            "version": VERSION,
            "fps": FPS,
            "styles": styles,
            "items": items,
            "source": source,
            "dancer": None,
            **({"foot_slide": foot_slide_by_style(motions)} if motions else {}),
            "config": {
                "seeds": seeds,
                "val_fraction": val_fraction,
                "size": size,
                "max_seconds": max_seconds,
                "teacher": teacher,
            },
        }
        (dst / "index.json").write_text(json.dumps(index, indent=1))
    return index


def _ballroom_items(dst: Path, motions: list, size: int, log=print) -> list[dict]:
    """Each ballroom sequence as danced, with the stretch of its own song it covers (front
    view; the offset is the data's own, unverified: docs/ballroom_sync.md)."""
    from train.data.real_motion import music_segment, project

    items = []
    for m in motions:
        poses = project(m, 0.0, FPS, (size, size))
        song = load_music(m.music)
        features = music_segment(song, m.music_offset_s, len(poses) / FPS)
        if features is None:
            continue
        n = min(len(features), len(poses))
        key = "ballroom_" + m.name.split("/")[-1]
        save_features(dst / "features" / f"{key}.npz", features[:n], song)
        poses = poses.slice(0, n)
        poses.meta.update({"song": key, "split": "train"})
        poses.save(dst / "dances" / f"{key}.npz")
        items.append(
            {
                "song": key,
                "style": m.style,
                "split": "train",
                "features": f"features/{key}.npz",
                "dance": f"dances/{key}.npz",
                "seed": 0,
                "licence": "research use (Tang et al. 2018)",
                "tempo": None,
            }
        )
    if motions:
        log(f"{len(items)} ballroom sequences with their own music")
    return items
