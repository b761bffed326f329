"""Hostile inputs: every loader, fed mutated and malformed files, fails only with InputError.

Each target gets a valid file of its kind, mutated by hypothesis (bit flips, overwritten
bytes, interesting integers such as huge sizes in headers, truncation, insertion), plus
hand-made hostile cases (headers declaring (10**9, 21, 2) arrays, deep JSON nesting, huge
numbers). A failure is any exception other than InputError, a run longer than the alarm
(a hang) or a traced allocation far beyond the input's size. Bounded: the whole file runs
in well under a minute. ``pytest -s`` prints how many inputs each loader took.
"""

from __future__ import annotations

import collections
import io
import json
import signal
import struct
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from generator.contract.errors import InputError
from generator.music import load_music
from generator.contract.poses import PoseSequence, read_openpose_frame
from generator.contract.weights import load_weights, save_weights
import hostile_inputs as hostile  # noqa: E402

FUZZ = settings(
    max_examples=60,
    deadline=None,
    database=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
ALARM_S = 10
MEMORY_LIMIT = 256 << 20  # traced bytes any one input may cost beyond a small multiple of its size
COUNTS: collections.Counter = collections.Counter()
OUTCOMES: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)


class Hang(Exception):
    pass


def _alarm(signum, frame):
    raise Hang(f"no answer within {ALARM_S} s")


def feed(name: str, load, path: Path, data: bytes | None = None) -> None:
    """Write ``data`` to ``path`` and run ``load(path)``: returning or InputError are the only passes."""
    if data is not None:
        path.write_bytes(data)
    COUNTS[name] += 1
    previous = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(ALARM_S)
    tracemalloc.start()
    try:
        load(path)
        OUTCOMES[name]["loaded"] += 1
    except InputError as err:
        assert str(err) and "\n" not in str(err)
        OUTCOMES[name]["InputError"] += 1
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    size = path.stat().st_size if path.is_file() else 0
    assert peak < MEMORY_LIMIT + 64 * size, f"{name}: {peak / 2**20:.0f} MiB for a {size}-byte input"


INTERESTING = [0, 1, 0x7F, 0xFF, 0x7FFF, 0xFFFF, 0x7FFFFFFF, 0xFFFFFFFF, 2**63 - 1, 2**64 - 1, 10**9, 10**12]


@st.composite
def mutations(draw, seed: bytes) -> bytes:
    data = bytearray(seed)
    for _ in range(draw(st.integers(1, 6))):
        pos = draw(st.integers(0, max(len(data) - 1, 0)))
        op = draw(st.sampled_from(["flip", "byte", "int", "truncate", "insert", "delete"]))
        if op == "flip" and data:
            data[pos] ^= 1 << draw(st.integers(0, 7))
        elif op == "byte" and data:
            data[pos] = draw(st.integers(0, 255))
        elif op == "int":
            width = draw(st.sampled_from([2, 4, 8]))
            value = draw(st.sampled_from(INTERESTING)) % (1 << (8 * width))
            data[pos : pos + width] = value.to_bytes(width, draw(st.sampled_from(["little", "big"])))
        elif op == "truncate":
            del data[pos:]
        elif op == "insert":
            data[pos:pos] = draw(st.binary(min_size=1, max_size=64))
        elif op == "delete":
            del data[pos : pos + draw(st.integers(1, 64))]
    return bytes(data)


def hostile_bytes(seed: bytes, headers: list[bytes]):
    """Mutations of a valid file, and random bytes behind a real format's magic."""
    return st.one_of(mutations(seed), st.builds(lambda h, b: h + b, st.sampled_from(headers), st.binary(max_size=512)))


# --- audio -------------------------------------------------------------------------------------


def _song_bytes(fmt: str, subtype: str | None = None) -> bytes:
    import soundfile as sf

    t = np.arange(int(1.3 * 8000)) / 8000
    buf = io.BytesIO()
    sf.write(buf, (0.3 * np.sin(2 * np.pi * 440 * t)).astype(np.float32), 8000, format=fmt, subtype=subtype)
    return buf.getvalue()


AUDIO_HEADERS = [
    b"RIFF\xff\xff\xff\xffWAVEfmt ",
    b"ID3\x04\x00\x00\x00\x00\x00\x00",
    b"\xff\xfb\x90\x64",
    b"OggS\x00\x02",
    b"fLaC\x00\x00\x00\x22",
]


@pytest.mark.parametrize("fmt,suffix", [("WAV", ".wav"), ("OGG", ".ogg"), ("MP3", ".mp3")])
def test_audio_loader(tmp_path, fmt, suffix):
    seed = _song_bytes(fmt)
    load = lambda p: load_music(p)  # noqa: E731
    feed("audio", load, tmp_path / f"seed{suffix}", seed)

    @FUZZ
    @given(hostile_bytes(seed, AUDIO_HEADERS))
    def run(data):
        feed("audio", load, tmp_path / f"song{suffix}", data)

    run()


# --- pose .npz ---------------------------------------------------------------------------------


def test_pose_npz_loader_hostile_files(tmp_path):
    for i, data in enumerate(hostile.hostile_npz_files()):
        feed("pose .npz", PoseSequence.load, tmp_path / f"hostile{i}.npz", data)


@pytest.mark.parametrize("compress", [False, True])
def test_pose_npz_loader_mutations(tmp_path, compress):
    seed = hostile.npz(hostile.pose_arrays(), compress)
    feed("pose .npz", PoseSequence.load, tmp_path / "seed.npz", seed)

    @FUZZ
    @given(hostile_bytes(seed, [b"PK\x03\x04", b"PK\x05\x06", b"\x93NUMPY\x01\x00"]))
    def run(data):
        feed("pose .npz", PoseSequence.load, tmp_path / "poses.npz", data)

    run()


# --- OpenPose JSON -----------------------------------------------------------------------------


def _person(rng=np.random.default_rng(1)):
    return {
        "person_id": [-1],
        "pose_keypoints_2d": rng.uniform(0, 1, 75).round(3).tolist(),
        "hand_right_keypoints_2d": rng.uniform(0, 1, 63).round(3).tolist(),
    }


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=80) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=120,
)


def test_openpose_json_loader(tmp_path):
    seed = json.dumps({"version": 1.3, "people": [_person(), _person()]}).encode()
    load = read_openpose_frame
    for data in [
        b"[" * 100000,
        b'{"people": [{"pose_keypoints_2d": [' + b"1" * 400 + b"]}]}",
        json.dumps({"people": [{"pose_keypoints_2d": [1e308] * 74 + [10**400]}]}).encode(),
        b'{"people": [{"pose_keypoints_2d": [NaN, Infinity' + b", 1" * 73 + b"]}]}",
        b'{"people": "everyone"}',
        b'{"people": [null]}',
        b"\xff\xfe\x00",
        b"",
    ]:
        feed("OpenPose JSON", load, tmp_path / "frame_keypoints.json", data)

    @FUZZ
    @given(
        st.one_of(
            mutations(seed),
            JSON_VALUES.map(lambda v: json.dumps({"people": [v]}).encode()),
            JSON_VALUES.map(lambda v: json.dumps({"people": [dict(_person(), pose_keypoints_2d=v)]}).encode()),
        )
    )
    def run(data):
        feed("OpenPose JSON", load, tmp_path / "frame_keypoints.json", data)

    run()


# --- weights files -----------------------------------------------------------------------------


def _weights_bytes(tmp_path: Path, config: dict | None = None) -> bytes:
    path = tmp_path / "seed.safetensors"
    save_weights(
        path,
        {"w": torch.arange(24.0).reshape(4, 6), "b": torch.zeros(6)},
        "generator",
        config or {"width": 4},
        extra={"styles": ["popping"]},
    )
    return path.read_bytes()


def test_weights_loader(tmp_path):
    seed = _weights_bytes(tmp_path)
    load = lambda p: load_weights(p, "generator")  # noqa: E731
    meta = {"format": "dance2video", "format_version": "1", "kind": "generator", "config": "{}"}
    cases = [
        struct.pack("<Q", 2**63) + b"{}",
        struct.pack("<Q", 2**40) + b"{" * 100,
        struct.pack("<Q", 7) + b"{}",
        hostile.safetensors_bytes(
            {"__metadata__": meta, "w": {"dtype": "F32", "shape": [10**9, 10**9], "data_offsets": [0, 16]}}, b"\0" * 16
        ),
        hostile.safetensors_bytes(
            {"__metadata__": meta, "w": {"dtype": "F32", "shape": [2], "data_offsets": [0, 2**60]}}
        ),
        hostile.safetensors_bytes({"__metadata__": dict(meta, config="[" * 100000)}),
        hostile.safetensors_bytes({"__metadata__": dict(meta, styles="[" * 100000)}),
        hostile.safetensors_bytes({"__metadata__": dict(meta, format_version="1e999")}),
        hostile.safetensors_bytes({"__metadata__": dict(meta, config="1" * 5000)}),
        hostile.safetensors_bytes({"__metadata__": dict(meta, config="[1, 2]")}),
        hostile.safetensors_bytes({"__metadata__": {"format": ["dance2video"]}}),
    ]
    for data in cases:
        feed("weights", load, tmp_path / "hostile.safetensors", data)

    @FUZZ
    @given(hostile_bytes(seed, [struct.pack("<Q", n) for n in (0, 8, 2**20, 2**32, 2**64 - 1)]))
    def run(data):
        feed("weights", load, tmp_path / "w.safetensors", data)

    run()


# --- video -------------------------------------------------------------------------------------


def _video_bytes(tmp_path: Path) -> bytes:
    from renderer.video import VideoWriter

    path = tmp_path / "seed.mp4"
    rng = np.random.default_rng(2)
    with VideoWriter(path, fps=10, size=(32, 32)) as w:
        for _ in range(6):
            w.write(rng.integers(0, 255, (32, 32, 3), dtype=np.uint8))
    return path.read_bytes()


def _read_all(path: Path) -> None:
    from renderer.video import read_video, video_info

    info = video_info(path)
    assert info["fps"] > 0
    for frame in read_video(path, max_frames=50):
        assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8


def test_video_loader(tmp_path):
    seed = _video_bytes(tmp_path)
    feed("video", _read_all, tmp_path / "seed.mp4", seed)
    unknown_codec = seed.replace(b"avc1", b"\x08vc1")  # found by atheris: video_info crashed on it
    for data in [
        b"",
        b"\x00\x00\x00\x18ftypmp42" + b"\0" * 100,
        _song_bytes("WAV"),
        b"\x1aE\xdf\xa3" + b"\xff" * 64,
        unknown_codec,
    ]:
        feed("video", _read_all, tmp_path / "hostile.mp4", data)

    @FUZZ
    @given(hostile_bytes(seed, [b"\x00\x00\x00\x20ftypisom", b"\x1aE\xdf\xa3", b"RIFF\x00\x00\x00\x00AVI "]))
    def run(data):
        feed("video", _read_all, tmp_path / "clip.mp4", data)

    run()


# --- dancer folder (the renderer's training data) ----------------------------------------------


class _DancerFolders:
    """A good 4-frame dancer folder; ``load_with(name, data)`` loads a copy with one file replaced."""

    def __init__(self, tmp_path: Path):
        from renderer_fixtures import make_dancer_folder
        from train.renderer_training.data import DancerFrames

        self.load = DancerFrames
        self.good = make_dancer_folder(tmp_path / "good", n=4, size=16)
        self.files = {
            p.relative_to(self.good).as_posix(): p.read_bytes() for p in sorted(self.good.rglob("*")) if p.is_file()
        }
        self.work = tmp_path / "work"

    def load_with(self, name: str, data: bytes | None) -> None:
        import shutil

        shutil.rmtree(self.work, ignore_errors=True)
        shutil.copytree(self.good, self.work)
        if data is None:
            (self.work / name).unlink()
        else:
            (self.work / name).write_bytes(data)
        feed("dancer folder", lambda p: self.load(p, 16), self.work)


def test_dancer_folder_frames_and_poses(tmp_path):
    import resource

    folders = _DancerFolders(tmp_path)
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    for name, data in [
        ("frames/000001.png", hostile.png_claiming(30000, 30000)),
        ("frames/000002.png", b""),
        ("frames/000003.png", None),
        ("poses.npz", None),
        ("poses.npz", b"PK\x05\x06" + b"\0" * 18),
    ]:
        folders.load_with(name, data)
    names = sorted(n for n in folders.files if n != "meta.json")

    @FUZZ
    @given(st.sampled_from(names).flatmap(lambda n: st.tuples(st.just(n), mutations(folders.files[n]))))
    def run(case):
        folders.load_with(*case)

    run()
    grown = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss_before) * 1024
    assert grown < MEMORY_LIMIT, f"peak memory grew by {grown >> 20} MiB"


def test_dancer_folder_meta_json(tmp_path):
    folders = _DancerFolders(tmp_path)
    for data in [
        b"[" * 100000,
        b'{"clip_starts": "x"}',
        b'{"clip_starts": [1e400]}',
        b'{"clip_starts": 5}',
        b"[]",
        b"\xff\xfe",
        b'{"clip_starts": [0',
    ] + [json.dumps(v).encode() for v in ([], 3, None)]:
        folders.load_with("meta.json", data)

    @FUZZ
    @given(st.one_of(mutations(folders.files["meta.json"]), JSON_VALUES.map(lambda v: json.dumps(v).encode())))
    def run(data):
        folders.load_with("meta.json", data)

    run()


# --- train.data.datasets: the synthetic index and AIST++ pickles --------------------------------------


def test_datasets_loaders(tmp_path):
    import pickle
    from train.data import datasets

    index = tmp_path / "index.json"
    for text in [
        "[" * 100000,
        '{"kind": "dance2video-synth", "items": 5}',
        '{"kind": "dance2video-synth", "items": ["x"]}',
        '{"kind": "dance2video-synth", "items": [{"split": "train"}]}',
        "[]",
    ]:
        index.write_text(text)
        feed("synthetic index", datasets.load_synthetic, tmp_path)
    seed = pickle.dumps({"keypoints2d": np.zeros((2, 5, 17, 3), np.float32)}, protocol=2)

    @FUZZ
    @given(mutations(seed))
    def run(data):
        feed("AIST++ pickle", datasets._aist_keypoints, tmp_path / "kp.pkl", data)

    run()


# --- AIST++ pickles: the opcode parser, never an unpickler ---------------------------------------


def _strict_pickle_load(path: Path) -> None:
    """``train.data.pkl_reader`` alone: anything but ``PickleRefused`` (or a result) is a finding
    (``_aist_keypoints`` maps many exception types to InputError and would hide them)."""
    from train.data import pkl_reader

    try:
        pkl_reader.loads(path.read_bytes())
    except pkl_reader.PickleRefused as err:
        raise InputError(path, str(err)) from None


def test_pickle_reader_hostile_and_mutated(tmp_path):
    import pickle

    target = tmp_path / "owned"
    for _, data in hostile.hostile_pickles(str(target)):
        feed("AIST++ pickle reader", _strict_pickle_load, tmp_path / "h.pkl", data)
    assert OUTCOMES["AIST++ pickle reader"]["loaded"] == 0 and not target.exists()
    arrays = {
        "keypoints2d": np.arange(2 * 3 * 17 * 3, dtype=np.float32).reshape(2, 3, 17, 3),
        "timestamps": np.arange(3),
        "scale": np.float64(1.5),
        "names": ["a", ("b", 2)],
    }
    seeds = [pickle.dumps(arrays, protocol=p) for p in (2, 4, 5)]

    @FUZZ
    @given(st.sampled_from(seeds).flatmap(mutations))
    def run(data):
        feed("AIST++ pickle reader", _strict_pickle_load, tmp_path / "kp.pkl", data)

    run()
    assert not target.exists()


# --- configs inside weights files, and multi-member .npz bombs -----------------------------------


def test_weights_config_bombs(tmp_path):
    from renderer.render import Renderer

    load = lambda p: Renderer.from_pretrained(p, device="cpu", precision="fp32")  # noqa: E731
    for _, config in hostile.renderer_config_bombs():
        save_weights(tmp_path / "bomb.safetensors", {"w": torch.zeros(2)}, "renderer", config)
        feed("renderer config", load, tmp_path / "bomb.safetensors")
    assert OUTCOMES["renderer config"]["loaded"] == 0
    fields = sorted(hostile.RENDERER_CONFIG["generator"])
    values = st.one_of(
        st.sampled_from(INTERESTING + [-1, -(2**63), 2**100]),
        st.floats(allow_nan=True),
        st.booleans(),
        st.none(),
        st.text(max_size=8),
        st.lists(st.integers(), max_size=3),
    )

    @settings(FUZZ, max_examples=40)
    @given(st.sampled_from(fields + ["size", "label_mode", "new_field"]), values)
    def run(field, value):
        config = json.loads(json.dumps(hostile.RENDERER_CONFIG))
        (config if field in ("size", "label_mode") else config["generator"])[field] = value
        try:
            save_weights(tmp_path / "w.safetensors", {"w": torch.zeros(2)}, "renderer", config)
        except ValueError:  # json refuses nothing here, but keep the fuzz about loading
            return
        feed("renderer config", load, tmp_path / "w.safetensors")

    run()


def test_npz_multi_member_bombs(tmp_path):
    for data in (
        hostile.npz_multi_member_bomb(),
        hostile.npz_multi_member_bomb(members=400, member_mb=1),
        hostile.npz_many_members(),
    ):
        feed("pose npz bomb", PoseSequence.load, tmp_path / "bomb.npz", data)
    assert OUTCOMES["pose npz bomb"]["loaded"] == 0


# --- run checkpoints ---------------------------------------------------------------------------


def test_checkpoint_loader(tmp_path):
    from train.run.checkpoint import CHECKPOINT, load_checkpoint, save_checkpoint

    model = torch.nn.Linear(3, 2)
    opt = torch.optim.Adam(model.parameters())
    model(torch.ones(1, 3)).sum().backward()
    opt.step()
    run_dir = tmp_path / "run"
    save_checkpoint(run_dir, 5, {"m": model}, {"o": opt})
    seed = (run_dir / CHECKPOINT).read_bytes()

    def load(path):
        load_checkpoint(path.parent, {"m": torch.nn.Linear(3, 2)}, {"o": opt})

    @settings(FUZZ, max_examples=30)
    @given(mutations(seed))
    def run(data):
        feed("checkpoint", load, tmp_path / "fuzz" / CHECKPOINT, data)

    (tmp_path / "fuzz").mkdir()
    run()


# Loaders fed a valid file among their inputs: if none of those loads, the loader rejects
# everything and the fuzzing above proves nothing.
SEEDED = ("audio", "pose .npz", "OpenPose JSON", "weights", "video", "dancer folder", "AIST++ pickle")


def test_report_fuzz_counts(capsys):
    """Prints the per-loader counts (run the file with -s to see them), and checks that the fuzzing
    bit: every loader took inputs and turned some away, and a seeded loader loaded its valid file."""
    with capsys.disabled():
        for name in sorted(COUNTS):
            print(f"\nfuzz {name}: {COUNTS[name]} inputs, {dict(OUTCOMES[name])}", end="")
        print()
    if not COUNTS:
        pytest.skip("run with the fuzz tests above (the whole file)")
    for name in COUNTS:
        assert OUTCOMES[name]["InputError"] > 0, f"{name}: no input was refused"
        if name in SEEDED:
            assert OUTCOMES[name]["loaded"] > 0, f"{name}: not even the valid file loaded"
