"""Arguments and progress reporting shared by the ``dance2video`` subcommands."""

from __future__ import annotations

import time

from renderer.app.progress import Progress

STYLE_HELP = (
    "a style name (see `dance2video styles`), a mix like 'hiphop:0.7,jazz:0.3', "
    "a reference pose clip REF.npz or a reference dancer video REF.mp4"
)


def add_style_args(p, default="hiphop"):
    p.add_argument("--style", default=default, help=f"{STYLE_HELP} (default: {default})")
    p.add_argument("--seed", type=int, default=0, help="random seed: same seed, same dance (default 0)")
    p.add_argument(
        "--generator",
        metavar="W.safetensors",
        default=None,
        help="dance generator weights (default: the shipped model)",
    )


def add_render_args(p):
    p.add_argument(
        "--dancer",
        metavar="W.safetensors",
        default=None,
        help="renderer weights of a dancer, or a shipped one: 'default' (the drawn dancer, best "
        "quality) or 'fast' (the same dancer, lower quality, real time end to end on 2 cores)",
    )
    p.add_argument(
        "--size", type=int, default=None, help="output frame size in pixels (default: the dancer model's, 256)"
    )
    p.add_argument(
        "--preview",
        choices=("none", "skeleton", "side-by-side"),
        default="none",
        help="draw the pose over the dancer (skeleton) or beside it (side-by-side)",
    )
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto", help="where the renderer runs")
    p.add_argument(
        "--precision",
        choices=("auto", "fp32", "bf16", "fp16"),
        default="auto",
        help="auto = the fastest of fp32/bf16 timed on this CPU at first use (cached); bf16 on CUDA",
    )


def check_number(flag: str, value, lo, hi):
    """A numeric flag must be finite and within [lo, hi] (argparse's float accepts nan and 1e9)."""
    import math
    from generator.contract.errors import InputError

    if value is None:
        return value
    if not math.isfinite(value) or not lo <= value <= hi:
        raise InputError(None, f"{flag} must be between {lo:g} and {hi:g}, got {value:g}")
    return value


def _same_file(a, b) -> bool:
    import os
    from pathlib import Path

    a, b = Path(a), Path(b)
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    except OSError:
        pass
    return a.resolve() == b.resolve()


def inputs_of(args) -> tuple:
    """Every file a command reads, as named on its command line: the song, a reference clip
    given to --style, the weights files, the poses (an output must be none of them)."""
    import os

    named = (getattr(args, name, None) for name in ("music", "style", "dancer", "generator", "poses"))
    return tuple(v for v in named if isinstance(v, str) and v and os.path.lexists(v))


def check_output(path, suffixes=(".mp4", ".m4v", ".mov"), inputs=()):
    """Fail before the slow work if the output cannot be written, or would overwrite an input."""
    import os
    from pathlib import Path
    from generator.contract.errors import InputError

    for other in inputs:
        if other is not None and _same_file(path, other):
            raise InputError(path, f"output is the same file as the input {other}; choose another name")
    path = Path(path)
    if path.is_dir():
        raise InputError(path, "output is a folder")
    if suffixes and path.suffix.lower() not in suffixes:
        raise InputError(path, f"output must end in {' or '.join(suffixes)}")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(path, f"output folder {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise InputError(path, f"output folder {parent} is not writable")
    if path.is_dir():
        raise InputError(path, "output is a folder")


def add_quiet_arg(p):
    p.add_argument(
        "-q",
        "--quiet",
        action="store_true",
        help="no progress on stderr (by default: a bar on a terminal, otherwise a line "
        "every few seconds with the stage, percent and time left)",
    )


def progress(args=None) -> Progress:
    """The command's progress reporter (renderer/app/progress.py); silent with --quiet."""
    return Progress("dance2video", quiet=bool(getattr(args, "quiet", False)))


def save_with_progress(result, output, progress: Progress):
    """``result.save(output)`` (a renderer.app.pipeline.DanceResult) with its frames counted on
    ``progress``; after the last frame the sound track is encoded and the file closed."""
    n = result.n_frames
    progress.stage("rendering", total=n)

    def step(k: int) -> None:
        progress.update(k)
        if progress.done >= n:
            progress.stage("encoding the sound track" if result.music is not None else "closing the video")

    path = result.save(output, progress=step)
    progress.stage(None)
    return path


def summary(path, duration: float, frames: int, started: float, timings=None) -> str:
    wall = time.perf_counter() - started
    stages = ""
    if timings is not None and timings.seconds:
        stages = " (" + ", ".join(f"{k} {v:.1f} s" for k, v in timings.seconds.items()) + ")"
    return (
        f"{path}: {duration:.1f} s of music, {frames} frames, {wall:.1f} s wall, "
        f"real-time factor {wall / max(duration, 1e-9):.2f}{stages}"
    )
