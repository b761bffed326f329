"""Coverage-guided fuzzing of every loader with atheris (libFuzzer) and a table of what it found.

    python tests/fuzz_loaders.py --seconds 20            # each target 20 s, in its own process
    python tests/fuzz_loaders.py --target weights --seconds 600
    python tests/fuzz_loaders.py --target pickle --seconds 60   # AIST++ pickles (train.data.pkl_reader)
    python tests/fuzz_loaders.py --target config --seconds 60   # renderer configs in weights files

A finding is any exception other than InputError (atheris saves the input as crash-*
under --out). Needs `pip install atheris`; the bounded CI version is tests/test_fuzz.py.
"""

from __future__ import annotations

import argparse
import io
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the packages when not installed; this folder (hostile_inputs) is first already


def _seeds(target: str, folder: Path) -> list[bytes]:
    import torch
    import hostile_inputs as hostile

    if target == "audio":
        import soundfile as sf

        t = np.arange(9000) / 8000
        out = []
        for fmt in ("WAV", "OGG", "MP3"):
            buf = io.BytesIO()
            sf.write(buf, (0.3 * np.sin(2 * np.pi * 440 * t)).astype(np.float32), 8000, format=fmt)
            out.append(buf.getvalue())
        return out
    if target == "pose":
        return [hostile.npz(hostile.pose_arrays()), hostile.npz(hostile.pose_arrays(), compress=True)]
    if target == "openpose":
        return [b'{"version": 1.3, "people": [{"pose_keypoints_2d": [' + b", ".join([b"0.5"] * 75) + b"]}]}"]
    if target in ("weights", "checkpoint"):
        from generator.contract.weights import save_weights
        from train.run.checkpoint import CHECKPOINT, save_checkpoint

        model = torch.nn.Linear(3, 2)
        if target == "weights":
            save_weights(folder / "w.safetensors", model.state_dict(), "generator", {"width": 3})
            return [(folder / "w.safetensors").read_bytes()]
        save_checkpoint(folder, 1, {"m": model}, {"o": torch.optim.Adam(model.parameters())})
        return [(folder / CHECKPOINT).read_bytes()]
    if target == "pickle":
        import pickle

        arrays = {"keypoints2d": np.zeros((2, 3, 17, 3), np.float32), "timestamps": np.arange(3)}
        return [pickle.dumps(arrays, protocol=p) for p in (2, 4, 5)] + [
            data for _, data in hostile.hostile_pickles(str(folder / "owned"))
        ]
    if target == "config":
        from generator.contract.weights import save_weights

        save_weights(folder / "r.safetensors", {"w": torch.zeros(2)}, "renderer", hostile.RENDERER_CONFIG)
        return [(folder / "r.safetensors").read_bytes()]
    if target == "video":
        from renderer.video import VideoWriter

        with VideoWriter(folder / "v.mp4", fps=10, size=(32, 32)) as w:
            for i in range(4):
                w.write(np.full((32, 32, 3), 40 * i, np.uint8))
        return [(folder / "v.mp4").read_bytes()]
    raise SystemExit(f"unknown target {target}")


def _loader(target: str):
    import torch
    from generator.music import load_music
    from generator.contract.poses import PoseSequence, read_openpose_frame
    from generator.contract.weights import load_weights
    from renderer.video import read_video, video_info
    from train.run.checkpoint import load_checkpoint

    def video(path):
        video_info(path)
        for _ in read_video(path, max_frames=20):
            pass

    from generator.contract.errors import InputError
    from renderer.render import Renderer
    from train.data import pkl_reader

    def pickle_(path):
        try:
            pkl_reader.loads(path.read_bytes())
        except pkl_reader.PickleRefused as err:
            raise InputError(path, str(err)) from None

    model = torch.nn.Linear(3, 2)
    return {
        "pickle": pickle_,
        "config": lambda p: Renderer.from_pretrained(p, device="cpu", precision="fp32"),
        "audio": load_music,
        "pose": PoseSequence.load,
        "openpose": read_openpose_frame,
        "weights": lambda p: load_weights(p, "generator"),
        "video": video,
        "checkpoint": lambda p: load_checkpoint(p.parent, {"m": model}, {"o": torch.optim.Adam(model.parameters())}),
    }[target]


def fuzz_one(target: str, seconds: int, out: Path) -> None:
    import atheris
    import av  # noqa: F401  (third-party modules first: only the project's own code is instrumented)
    import safetensors.torch  # noqa: F401
    import soundfile  # noqa: F401
    import soxr  # noqa: F401
    import torch  # noqa: F401

    with atheris.instrument_imports(include=["generator", "renderer", "train"]):
        import generator.music  # noqa: F401
        import generator.contract.poses  # noqa: F401
        import generator.contract.weights  # noqa: F401
        import renderer.video  # noqa: F401
        import train.run.checkpoint  # noqa: F401
        import train.data.pkl_reader  # noqa: F401
        import generator.contract.config_check  # noqa: F401
        import renderer.render  # noqa: F401
    from generator.contract.errors import InputError

    work = Path(tempfile.mkdtemp())
    corpus = out / f"corpus_{target}"
    corpus.mkdir(parents=True, exist_ok=True)
    for i, seed in enumerate(_seeds(target, work)):
        (corpus / f"seed{i}").write_bytes(seed)
    load = _loader(target)
    path = (
        work
        / {
            "audio": "song.wav",
            "pose": "p.npz",
            "openpose": "f.json",
            "weights": "w.safetensors",
            "video": "v.mp4",
            "checkpoint": "checkpoint.safetensors",
            "pickle": "kp.pkl",
            "config": "r.safetensors",
        }[target]
    )

    def one_input(data: bytes) -> None:
        path.write_bytes(data)
        try:
            load(path)
        except InputError:
            pass

    atheris.Setup(
        [
            sys.argv[0],
            f"-max_total_time={seconds}",
            "-rss_limit_mb=4096",
            "-timeout=10",
            f"-artifact_prefix={out}/{target}-",
            "-max_len=65536",
            str(corpus),
        ],
        one_input,
    )
    atheris.Fuzz()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--target", help="one of audio pose openpose weights video checkpoint pickle config (default: all)")
    ap.add_argument("--seconds", type=int, default=20)
    ap.add_argument("--out", default="fuzz_out")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    out = Path(args.out).resolve()
    out.mkdir(exist_ok=True)
    if args.worker:
        fuzz_one(args.target, args.seconds, out)
        return
    targets = (
        [args.target]
        if args.target
        else ["audio", "pose", "openpose", "weights", "video", "checkpoint", "pickle", "config"]
    )
    print(f"{'loader':<12} {'inputs':>9} {'seconds':>8} {'coverage':>9}  findings")
    for target in targets:
        proc = subprocess.run(
            [
                sys.executable,
                __file__,
                "--worker",
                "--target",
                target,
                "--seconds",
                str(args.seconds),
                "--out",
                str(out),
            ],
            capture_output=True,
            text=True,
        )
        log = proc.stdout + proc.stderr
        runs = re.findall(r"Done (\d+) runs in (\d+) second", log)
        cov = re.findall(r"cov: (\d+)", log)
        crashes = sorted(p.name for p in out.glob(f"{target}-*"))
        inputs, secs = runs[-1] if runs else ("?", "?")
        finding = (
            "none"
            if proc.returncode == 0 and not crashes
            else (re.findall(r"(\w+Error: [^\n]{0,80})", log) or [f"exit {proc.returncode}"])[-1] + f" -> {crashes}"
        )
        print(f"{target:<12} {inputs:>9} {secs:>8} {cov[-1] if cov else '?':>9}  {finding}")


if __name__ == "__main__":
    main()
