"""Issue #32's file defects, one case each and a few variants a file kind allows: tiny files that
would take gigabytes (a pickle of shared references, a long pose reference, a wav "at 8 Hz",
a checkpoint naming one tensor many times, a 12,000 x 12,000 PNG), dancer-folder paths that
lead outside or to a FIFO, metadata of the wrong type or nested 100,000 deep, the sweep of
temporaries, an output onto a --style reference, and SIGTERM while a video is being written.

The loaders run in one child process under a memory cap (RLIMIT_AS), so a bomb fails fast
instead of eating the machine, and the child's own peak RSS must stay under 1.5 GB."""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

import hostile_inputs as hostile
from generator.contract.constants import SAMPLE_RATE
from generator.contract.files import STALE_SECONDS, TEMP_PREFIX, atomic_path, sweep_stale
from conftest import interruptible

ROOT = Path(__file__).resolve().parents[1]
CAP_BYTES = 4 << 30  # address space of the child (torch maps ~1 GB it never touches)
PEAK_RSS = 1536 << 20  # what the issue allows a hostile input to take


# --- hostile files -----------------------------------------------------------------------------


def pickle_of_shared_tuples(levels: int = 40) -> bytes:
    """t[k+1] = (t[k], t[k]) through the memo, each appended to a list: 2**40 tuples if every
    reference were built anew (issue #32: 181 bytes, 6.8 GB)."""
    out = b"\x80\x02]\x94N\x94a"
    for i in range(1, levels):
        out += b"h" + bytes([i]) + b"h" + bytes([i]) + b"\x86\x94a"
    return out + b"."


def pickle_of_shared_array_data(copies: int = 4000, size: int = 200_000) -> bytes:
    """One bytes value in the memo used as the data of thousands of arrays (800 MB of copies)."""
    frombuffer = b"cnumpy._core.numeric\n_frombuffer\n"
    dtype = b"cnumpy\ndtype\nU\x02u1\x85R"
    out = b"\x80\x02]q\x00B" + struct.pack("<I", size) + b"\0" * size + b"q\x01a"
    one = frombuffer + b"(h\x01" + dtype + b"J" + struct.pack("<i", size) + b"\x85U\x01Ct" + b"Ra"
    return out + one * copies + b"."


def wav_with_rate(path: Path, rate: int, seconds_of_data: float = 5.0) -> Path:
    sf.write(str(path), np.zeros(int(rate * seconds_of_data) or 220_000, np.int16), rate, subtype="PCM_16")
    return path


def wav_of_minutes(path: Path, minutes: float = 70, rate: int = 1000) -> Path:
    """4 MB of 8-bit samples at 1 kHz: 70 minutes, 370 MB once resampled to 22,050 Hz."""
    sf.write(str(path), np.zeros(int(minutes * 60 * rate), np.int16), rate, subtype="PCM_U8")
    return path


def long_reference(path: Path, frames: int = 130_000) -> Path:
    """75 kB of poses at 1 fps: 36 hours of reference clip, 6 GB when resampled to 30 fps."""
    from generator.contract.poses import PoseSequence

    PoseSequence(np.full((frames, 21, 2), 100, np.float32), np.ones((frames, 21), np.float32), 1.0).save(path)
    return path


def room_folder(folder: Path, plate_name, **meta) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    body = {"crop_boxes": [[10, 10, 60, 60]], "background_full_scale": 1.0, "background_full": plate_name}
    body.update(meta)
    (folder / "meta.json").write_text(json.dumps(body))
    return folder


def make_cases(tmp: Path) -> dict[str, tuple[str, str]]:
    """name -> (loader, path): the loader is named in the child (``LOADERS``)."""
    import cv2
    import torch
    from generator.contract.weights import save_weights

    cases = {}
    (tmp / "shared_tuples.pkl").write_bytes(pickle_of_shared_tuples())
    (tmp / "shared_arrays.pkl").write_bytes(pickle_of_shared_array_data())
    cases["9 pickle of shared tuples"] = ("pickle_small", "shared_tuples.pkl")
    cases["9 pickle of shared array data"] = ("pickle", "shared_arrays.pkl")
    cases["10 long pose reference"] = ("reference", str(long_reference(tmp / "long_ref.npz").name))
    cases["11 wav at 8 Hz"] = ("music", wav_with_rate(tmp / "rate8.wav", 8, 0).name)
    cases["11 wav at 1 MHz"] = ("music", wav_with_rate(tmp / "rate1M.wav", 1_000_000, 0.1).name)
    cases["11 wav of 70 minutes at 1 kHz"] = ("music", wav_of_minutes(tmp / "long.wav").name)
    # 12: a checkpoint whose JSON names one 8 MB tensor as an array a thousand times.
    from safetensors.torch import save_file
    from train.run.checkpoint import FORMAT, _digest

    tensors = {"blob": torch.zeros(8 << 20, dtype=torch.uint8)}
    ref = {"__ndarray__": "blob", "dtype": "|u1", "shape": [8 << 20]}
    state = json.dumps({"models": {}, "optimizers": {}, "schedulers": {}, "extra": {"x": [ref] * 1000}, "rng": {}})
    save_file(
        tensors,
        str(tmp / "checkpoint.safetensors"),
        metadata={
            "format": FORMAT,
            "format_version": "1",
            "kind": "run",
            "step": "1",
            "state": state,
            "sha256": _digest(tensors, state),
        },
    )
    cases["12 checkpoint naming one tensor 1000 times"] = ("checkpoint", "checkpoint.safetensors")
    # 13: PNG headers that declare 12,000 x 12,000 and 100,000 x 1 pixels.
    (tmp / "huge.png").write_bytes(hostile.png_claiming(12000, 12000))
    (tmp / "wide.png").write_bytes(hostile.png_claiming(100_000, 1))
    room_folder(tmp / "room_huge", "huge.png")
    (tmp / "room_huge" / "huge.png").write_bytes(hostile.png_claiming(12000, 12000))
    cases["13 12000 x 12000 png as a room plate"] = ("room", "room_huge")
    cases["13 12000 x 12000 png as an image"] = ("image", "huge.png")
    cases["13 100000 x 1 png as an image"] = ("image", "wide.png")
    # 8: plate paths that lead out of the folder, or to a FIFO.
    cv2.imwrite(str(tmp / "outside.png"), np.zeros((64, 64, 3), np.uint8))
    room_folder(tmp / "room_abs", str(tmp / "outside.png"))
    room_folder(tmp / "room_up", "../outside.png")
    room_folder(tmp / "room_link", "plate.png")
    os.symlink(tmp / "outside.png", tmp / "room_link" / "plate.png")
    room_folder(tmp / "room_fifo", "plate.png")
    os.mkfifo(tmp / "room_fifo" / "plate.png")
    room_folder(tmp / "room_meta_fifo", "plate.png")
    (tmp / "room_meta_fifo" / "meta.json").unlink()
    os.mkfifo(tmp / "room_meta_fifo" / "meta.json")
    for name in ("room_abs", "room_up", "room_link", "room_fifo", "room_meta_fifo"):
        cases[f"8 {name}"] = ("room", name)
    # 14: metadata of the wrong type, JSON nested 100,000 deep.
    room_folder(tmp / "room_deep", "plate.png")
    (tmp / "room_deep" / "meta.json").write_text("[" * 100_000 + "]" * 100_000)
    room_folder(tmp / "room_scale_str", "plate.png", background_full_scale="1")
    room_folder(tmp / "room_boxes_str", "plate.png", crop_boxes="wide")
    room_folder(tmp / "room_name_list", ["plate.png"])
    room_folder(tmp / "room_meta_list", "plate.png")
    (tmp / "room_meta_list" / "meta.json").write_text("[1, 2]")
    for name in ("room_deep", "room_scale_str", "room_boxes_str", "room_name_list", "room_meta_list"):
        cases[f"14 {name}"] = ("room", name)
    weights = dict(hostile.RENDERER_CONFIG, generator=dict(hostile.RENDERER_CONFIG["generator"]))
    from renderer.render import build_net, RendererConfig

    net = build_net(RendererConfig.from_dict(weights).net)
    for name, extra in (
        ("dancer_list", {"dancer": [1, 2]}),
        ("pose_stats_str", {"dancer": {"pose_stats": "tall"}}),
        (
            "pose_stats_size",
            {
                "dancer": {
                    "pose_stats": {
                        "far_y": 1,
                        "near_y": 2,
                        "far_height": 3,
                        "near_height": 4,
                        "centre_x": 5,
                        "size": [10**12, 1],
                    }
                }
            },
        ),
    ):
        save_weights(tmp / f"{name}.safetensors", net.state_dict(), "renderer", weights, extra=extra)
        cases[f"14 renderer weights {name}"] = ("renderer", f"{name}.safetensors")
    # A metadata entry nested 100,000 deep (written by hand: no writer of ours makes one).
    from safetensors import safe_open

    with safe_open(str(tmp / "dancer_list.safetensors"), framework="pt") as f:
        meta = dict(f.metadata())
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    meta["training"] = "[" * 100_000 + "]" * 100_000
    save_file(tensors, str(tmp / "deep_extra.safetensors"), metadata=dict(meta, dancer="{}"))
    cases["14 renderer weights deep_extra"] = ("renderer", "deep_extra.safetensors")
    return cases


CHILD = textwrap.dedent("""
    import json, resource, signal, sys, time
    from pathlib import Path
    resource.setrlimit(resource.RLIMIT_AS, ({cap}, {cap}))
    signal.alarm(60)        # a FIFO or a loop must not hang the test
    from generator.contract.errors import InputError
    tmp, cases = Path(sys.argv[1]), json.loads(sys.argv[2])

    def pickle_small(p):   # shared references are fine when they stay shared: tiny, quick
        from train.data.pkl_reader import loads
        loads(p.read_bytes())
        raise InputError(p, "accepted, and stayed small")

    def pickle(p):
        from train.data.pkl_reader import loads, PickleRefused
        try:
            loads(p.read_bytes())
        except PickleRefused as err:
            raise InputError(p, str(err))

    def reference(p):
        from generator.contract.poses import PoseSequence
        from generator.style import normalized_clip
        poses = PoseSequence.load(p)
        poses.meta["source"] = str(p)
        normalized_clip(poses, 30.0)

    def music(p):
        from generator.music import load_music
        load_music(p)

    def checkpoint(p):
        from train.run.checkpoint import read_checkpoint
        read_checkpoint(p)

    def room(p):
        from renderer.crop import Room
        Room.from_folder(p)

    def image(p):
        from generator.contract.inputs import read_image
        read_image(p)

    def renderer(p):
        from renderer.render import Renderer
        Renderer.from_pretrained(p, device="cpu", precision="fp32")

    out = {{}}
    for name, (loader, rel) in cases.items():
        t0 = time.monotonic()
        try:
            globals()[loader](tmp / rel)
            out[name] = ["accepted", ""]
        except InputError as err:
            out[name] = ["refused", str(err)]
        except BaseException as err:
            out[name] = [type(err).__name__, str(err)[:200]]
        out[name].append(round(time.monotonic() - t0, 2))
    hwm = [l for l in open("/proc/self/status") if l.startswith("VmHWM:")]
    out["peak"] = int(hwm[0].split()[1]) * 1024
    print(json.dumps(out))
""")


@pytest.fixture(scope="module")
def loader_results(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("hostile")
    cases = make_cases(tmp)
    code = CHILD.format(cap=CAP_BYTES)
    out = subprocess.run(
        [sys.executable, "-c", code, str(tmp), json.dumps(cases)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
        env=dict(os.environ, OMP_NUM_THREADS="1"),
    )
    assert out.returncode == 0, out.stderr[-3000:]
    results = json.loads(out.stdout.strip().splitlines()[-1])
    return tmp, cases, results


EXPECTED = {  # a word of each refusal: the one-line error names the problem
    "9 pickle of shared tuples": "accepted, and stayed small",
    "9 pickle of shared array data": "more than its own data",
    "10 long pose reference": "at most 600 s",
    "11 wav at 8 Hz": "sample rate 8 Hz is out of range",
    "11 wav at 1 MHz": "sample rate 1000000 Hz is out of range",
    "11 wav of 70 minutes at 1 kHz": "at most 3600 s",
    "12 checkpoint naming one tensor 1000 times": "referenced more than once",
    "13 12000 x 12000 png as a room plate": "too large",
    "13 12000 x 12000 png as an image": "too large",
    "13 100000 x 1 png as an image": "too large",
    "8 room_abs": "leads outside the folder",
    "8 room_up": "leads outside the folder",
    "8 room_link": "leads outside the folder (a symlink)",
    "8 room_fifo": "not a regular file",
    "8 room_meta_fifo": "not a regular file",
    "14 room_deep": "nests deeper than 64 levels",
    "14 room_scale_str": "has no full-frame plate and crop boxes",
    "14 room_boxes_str": "has no full-frame plate and crop boxes",
    "14 room_name_list": "background_full must be a file name",
    "14 room_meta_list": "has no full-frame plate and crop boxes",
    "14 renderer weights dancer_list": "metadata dancer: must be a mapping",
    "14 renderer weights pose_stats_str": "metadata dancer.pose_stats: must be a mapping",
    "14 renderer weights pose_stats_size": "is out of range",
    "14 renderer weights deep_extra": "nests deeper than 64 levels",
}


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_hostile_file_is_one_line_refusal(loader_results, name):
    tmp, cases, results = loader_results
    state, message, seconds = results[name]
    assert state == "refused", (name, state, message)
    assert EXPECTED[name] in message and "\n" not in message, (name, message)
    assert seconds < 30, (name, seconds)


def test_hostile_files_stay_under_the_memory_bound(loader_results):
    tmp, cases, results = loader_results
    assert max(p.stat().st_size for p in tmp.iterdir() if p.is_file()) < 10 << 20
    assert results["peak"] < PEAK_RSS, results["peak"]


def test_hostile_files_are_left_as_they_were(loader_results):
    """Loaders write nothing and delete nothing: the outside plate is still there, alone."""
    tmp, cases, results = loader_results
    assert (tmp / "outside.png").is_file()
    assert not [p for p in tmp.rglob("*") if p.name.startswith(TEMP_PREFIX)]


def test_good_room_folder_still_loads(tmp_path):
    import cv2
    from renderer.crop import Room

    folder = room_folder(tmp_path / "room", "plates/full.png")
    (folder / "plates").mkdir()
    cv2.imwrite(str(folder / "plates" / "full.png"), np.full((64, 96, 3), 80, np.uint8))
    assert Room.from_folder(folder).size == (96, 64)


# --- 6. the sweep of temporaries ---------------------------------------------------------------


def test_sweep_removes_only_its_own_old_temporaries(tmp_path):
    photos = tmp_path / ".photos.2023.holidays"  # issue #32: deleted by the old sweep
    photos.mkdir()
    (photos / "beach.jpg").write_bytes(b"jpeg")
    dead_pid = 2**22 + 12345  # above any pid_max: never a live process
    old = time.time() - STALE_SECONDS - 60
    ours_old = tmp_path / f"{TEMP_PREFIX}{dead_pid}.abcd1234"
    ours_new = tmp_path / f"{TEMP_PREFIX}{dead_pid}.efgh5678"
    lookalike = tmp_path / f"{TEMP_PREFIX}{dead_pid}.ijkl9012"  # not a private folder: a user's
    for folder in (ours_old, ours_new, lookalike):
        folder.mkdir(mode=0o700)
        (folder / "out.mp4").write_bytes(b"partial")
    lookalike.chmod(0o755)
    for p in (ours_old, ours_old / "out.mp4", lookalike, lookalike / "out.mp4", photos):
        os.utime(p, (old, old))
    plain = tmp_path / f"{TEMP_PREFIX}{dead_pid}.mnop3456"  # a file of that name is not ours
    plain.write_bytes(b"a user's file")
    os.utime(plain, (old, old))
    assert sweep_stale(tmp_path) == [ours_old]
    with atomic_path(tmp_path / "out.mp4") as tmp:
        tmp.write_bytes(b"video")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [photos.name, ours_new.name, lookalike.name, plain.name, "out.mp4"]
    )
    assert (photos / "beach.jpg").read_bytes() == b"jpeg"


# --- 7. an output onto an input given to --style -----------------------------------------------


@pytest.mark.parametrize("command", ["make", "generate"])
def test_output_onto_the_style_reference_is_refused(tmp_path, capfd, command):
    from generator.contract.poses import PoseSequence
    from renderer.app.cli import main

    song = tmp_path / "song.wav"
    t = np.arange(2 * SAMPLE_RATE) / SAMPLE_RATE
    sf.write(str(song), (0.2 * np.sin(2 * np.pi * 330 * t)).astype(np.float32), SAMPLE_RATE)
    ref = tmp_path / "ref.npz"
    PoseSequence(np.full((40, 21, 2), 100, np.float32), None, 30.0).save(ref)
    before = ref.read_bytes()
    link = tmp_path / "link.npz"
    os.symlink(ref, link)
    for out in (ref, link):
        args = [command, str(song), "-o", str(out), "--style", str(ref)]
        if command == "make":  # the poses side output onto the reference, the video elsewhere
            args = [command, str(song), "-o", str(tmp_path / "v.mp4"), "--style", str(ref), "--poses-out", str(out)]
        assert main(args) == 2
        err = capfd.readouterr().err.strip()
        assert "output is the same file as the input" in err and "\n" not in err, err
    assert ref.read_bytes() == before and not (tmp_path / "v.mp4").exists()


# --- 15. SIGTERM while a video is being written --------------------------------------------------

WRITER = textwrap.dedent("""
    import argparse, sys, time
    import numpy as np
    from generator.contract.cli import run_main

    def write(args):
        from renderer.video import VideoWriter
        with VideoWriter(args.out, 30, (64, 64)) as w:
            for i in range(300):
                w.write(np.full((64, 64, 3), i % 255, np.uint8))
                if i == 30:
                    print("writing", flush=True)
                time.sleep(0.02)

    parser = argparse.ArgumentParser(prog="dance2video")
    sub = parser.add_subparsers()
    p = sub.add_parser("write")
    p.add_argument("out")
    p.set_defaults(func=write)
    sys.exit(run_main(parser, ["write", sys.argv[1]]))
""")


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_stop_signal_while_encoding_exits_128_plus_signal_and_leaves_nothing(tmp_path, signum):
    """The old handler removed the temporary first, so the encoder's close failed with an OSError
    and the command ended with 2, the bad-input status."""
    out = tmp_path / "out.mp4"
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
        env=dict(os.environ, OMP_NUM_THREADS="1"),
        preexec_fn=interruptible,
    )
    assert proc.stdout.readline().strip() == "writing"
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signum, err
    assert "Traceback" not in err and err.strip().count("\n") == 0, err
    assert err.strip() == f"dance2video: stopped by {signal.Signals(signum).name}"
    assert sorted(p.name for p in tmp_path.iterdir()) == []
