"""The planted faults: what each breaks (from outside the code, see ``patching``) and the
tests that must catch it. Add a fault here together with the test that catches it.

Each entry: name -> Fault(what a user would see, patches, test selection). The selection is
what ``python -m tests.faults`` runs with that fault planted: only the tests meant to catch
it, so the whole table takes minutes, not a suite run per fault.
"""

from __future__ import annotations

import itertools
import os
from dataclasses import dataclass, field

import numpy as np

from tests.faults.patching import Patch, install

FOREARMS = (("r_elbow", "r_wrist"), ("l_elbow", "l_wrist"))
HALF_BEAT_FRAMES = 8  # half a beat at 112 BPM and 30 fps (the suite's songs run 100-130 BPM)
AUDIO_LAG_S = 0.05


@dataclass(frozen=True)
class Fault:
    seen: str  # what a user would see
    patches: tuple[Patch, ...]
    tests: tuple[str, ...]  # pytest node ids or files, relative to the repository root
    also: tuple[str, ...] = field(default=())  # other faults planted with it


# --- the generator ------------------------------------------------------------------------


def _poses_after(change):
    """A replacement of DanceGenerator.generate_normalized whose poses go through ``change``."""

    def make(original):
        def faulty(self, *args, **kwargs):
            out, seams = original(self, *args, **kwargs)
            return np.ascontiguousarray(change(out.copy()), np.float32), seams

        return faulty

    return make


def _frozen(out):
    out[:] = out[:1]
    return out


def _half_beat_late(out):
    out[HALF_BEAT_FRAMES:] = out[:-HALF_BEAT_FRAMES].copy()
    out[:HALF_BEAT_FRAMES] = out[:1]
    return out


def _drifting_forearms(out):
    """Wrists (and hands) slide out along the forearm: 0 % longer at the start, 25 % at the end."""
    from generator.contract.skeleton import J

    grow = np.linspace(0.0, 0.25, len(out), dtype=np.float32)[:, None]
    for side in "rl":
        elbow, wrist, hand = J[f"{side}_elbow"], J[f"{side}_wrist"], J[f"{side}_hand"]
        shift = (out[:, wrist] - out[:, elbow]) * grow
        out[:, wrist] += shift
        out[:, hand] += shift
    return out


def _long_forearms(original):
    def faulty(pose):
        from generator.contract.skeleton import J
        from generator.model import KINEMATIC_TREE

        lengths = original(pose).clone()
        for a, b in FOREARMS:
            lengths[..., KINEMATIC_TREE.index((J[a], J[b]))] *= 1.3
        return lengths

    return faulty


def _zero_style(original):
    def faulty(self, style):
        c_s, label = original(self, style)
        return np.zeros_like(c_s), label

    return faulty


def _one_style(original):
    def faulty(self, style):
        return original(self, self.styles[0])

    return faulty


GENERATE = ("generator.sampling", "DanceGenerator.generate_normalized")

# --- the renderer -------------------------------------------------------------------------


def _mirrored_label(original):
    """The label map of the mirror image: the left arm drawn where the right one is."""

    def faulty(keypoints, confidence, size, mode="rgb"):
        from generator.contract.skeleton import mirror

        kp, cf = mirror(np.asarray(keypoints, np.float32), np.asarray(confidence, np.float32), size[0])
        return original(kp, cf, size, mode)

    return faulty


def _sides_relabelled(original):
    """Each side's joints given the other side's name: the same lines, the other side's colours."""

    def faulty(keypoints, confidence, size, mode="rgb"):
        from generator.contract.skeleton import MIRROR

        return original(np.asarray(keypoints)[list(MIRROR)], np.asarray(confidence)[list(MIRROR)], size, mode)

    return faulty


def _blank_every_seventh(original):
    calls = itertools.count()

    def faulty(img):
        frame = original(img)
        return np.zeros_like(frame) if next(calls) % 7 == 3 else frame

    return faulty


def _halves_swapped(original):
    def faulty(self, *args, **kwargs):
        frames = list(original(self, *args, **kwargs))
        half = len(frames) // 2
        yield from frames[half:] + frames[:half]

    return faulty


def _holds_every_frame(original):
    def faulty(self, *args, **kwargs):
        yield from list(original(self, *args, **kwargs))

    return faulty


# --- video and sound ----------------------------------------------------------------------


class _LateSource:
    """A song source whose first block is AUDIO_LAG_S of silence: the sound lags the picture."""

    def __init__(self, source):
        self.source, self.rate, self.channels = source, source.rate, source.channels

    def __iter__(self):
        yield np.zeros((int(AUDIO_LAG_S * self.rate), self.channels), np.float32)
        yield from self.source

    def close(self):
        self.source.close()


def _audio_late(original):
    def faulty(self):
        if self._source is not None:
            source, self._source = self._source, _LateSource(self._source)
            try:
                return original(self)
            finally:
                self._source = source
        blocks = self._mono_blocks
        silence = np.zeros((int(AUDIO_LAG_S * self.music.sample_rate), 1), np.float32)
        self._mono_blocks = lambda: itertools.chain([silence], blocks())
        try:
            return original(self)
        finally:
            del self._mono_blocks

    return faulty


def _no_music(original):
    def faulty(self, path, fps, size, music=None, *args, **kwargs):
        return original(self, path, fps, size, None, *args, **kwargs)

    return faulty


def _empty_output(original):
    def faulty(self, exc_type, exc, tb):
        result = original(self, exc_type, exc, tb)
        if exc_type is None and self.path.exists():
            self.path.write_bytes(b"")
        return result

    return faulty


# --- checks on input ----------------------------------------------------------------------


def _accept_any_pickle(original):
    def faulty(data):
        return {"keypoints2d": np.zeros((1, 1, 17, 3), np.float32)}  # whatever it held: nothing refused

    return faulty


def _no_config_check(original):
    def faulty(kind, config, source=None):
        return config

    return faulty


def _no_build_budget(original):
    def faulty(source, build, tensors=None, max_params=None):
        return build()

    return faulty


def _serve_any_file(original):
    """A static-file route that joins the URL to the assets folder unchecked (path traversal)."""

    def faulty(self):
        from importlib import resources
        from urllib.parse import unquote, urlparse

        path = unquote(urlparse(self.path).path)
        if path in ("/", "/index.html") or path.startswith("/api/"):
            return original(self)
        target = os.path.join(str(resources.files("renderer") / "assets"), path[1:])
        if not os.path.isfile(target):
            return original(self)
        with open(target, "rb") as f:
            body = f.read()
        self.send_response(200)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    return faulty


# --- training -------------------------------------------------------------------------------


def _resume_from_zero(original):
    def faulty(self):
        return 0

    return faulty


def _validation_trained_on(original):
    def faulty(self, val_fraction):
        _, val = original(self, val_fraction)
        return self.pair_ends, val

    return faulty


def _synthetic_train_gets_everything(original):
    def faulty(root, split="train"):
        return original(root, None if split == "train" else split)

    return faulty


def _silent_pose_model(original):
    def faulty(self, *args, **kwargs):
        return None

    return faulty


def _no_beats(original):
    def faulty(*args, **kwargs):
        return np.zeros_like(original(*args, **kwargs))

    return faulty


P = Patch
FAULTS: dict[str, Fault] = {
    # The 11 the suite caught before, and two config bypasses at once.
    "frozen dance": Fault(
        "the dancer stands still", (P(*GENERATE, _poses_after(_frozen)),), ("tests/test_generator.py",)
    ),
    "zeroed style": Fault(
        "every style dances alike",
        (P("generator.sampling", "DanceGenerator._resolve", _zero_style),),
        ("tests/test_generator.py",),
    ),
    "constant style": Fault(
        "the style chosen is ignored",
        (P("generator.sampling", "DanceGenerator._resolve", _one_style),),
        ("tests/test_generator.py",),
    ),
    "half-beat shift": Fault(
        "moves land between the beats",
        (P(*GENERATE, _poses_after(_half_beat_late)),),
        ("tests/test_dance_quality.py::test_every_style_moves_like_its_real_dancers_rigidly_on_the_beat",),
    ),
    "blank frame": Fault(
        "black frames flash in the video",
        (P("renderer.render", "to_uint8", _blank_every_seventh),),
        ("tests/test_renderer.py",),
    ),
    "streams out of order": Fault(
        "the video jumps back and forth",
        (P("renderer.render", "Renderer._render_parallel", _halves_swapped),),
        ("tests/test_renderer.py",),
    ),
    "50 ms audio lag": Fault(
        "the sound lags the dance",
        (P("renderer.video", "VideoWriter._write_audio", _audio_late),),
        ("tests/test_audio_sync.py",),
    ),
    "no audio": Fault(
        "a silent video", (P("renderer.video", "VideoWriter.__init__", _no_music),), ("tests/test_video.py",)
    ),
    "missing or empty output": Fault(
        "an empty mp4", (P("renderer.video", "VideoWriter.__exit__", _empty_output),), ("tests/test_video.py",)
    ),
    "silent MediaPipe": Fault(
        "prepare finds nobody in a video of a dancer",
        (P("renderer.detect.backends", "MediaPipeBackend._run", _silent_pose_model),),
        ("tests/test_prepare.py",),
    ),
    "zeroed beats": Fault(
        "the dance ignores the beat", (P("generator.music", "beat_flags", _no_beats),), ("tests/test_music.py",)
    ),
    "pickle bypass": Fault(
        "a hostile AIST++ file is read",
        (P("train.data.datasets", "safe_unpickle", _accept_any_pickle),),
        ("tests/test_security.py",),
    ),
    "config bypass": Fault(
        "a weights file with a huge config is built",
        (P("generator.contract.weights", "check_config", _no_config_check),),
        ("tests/test_security.py",),
    ),
    "two config bypasses": Fault(
        "a config bomb reaches the constructors",
        (
            P("generator.contract.weights", "check_config", _no_config_check),
            P("generator.sampling", "build_checked", _no_build_budget),
            P("renderer.render", "build_checked", _no_build_budget),
        ),
        ("tests/test_config_bombs.py",),
    ),
    # The 5 the suite missed.
    "forearms 30 % long": Fault(
        "the dancer's forearms are too long",
        (P("generator.sampling", "bone_lengths", _long_forearms),),
        ("tests/test_bone_lengths.py",),
    ),
    "drifting bone lengths": Fault(
        "the arms grow over the song",
        (P(*GENERATE, _poses_after(_drifting_forearms)),),
        ("tests/test_bone_lengths.py",),
    ),
    "left/right swapped in the renderer": Fault(
        "the dancer raises the other arm",
        (P("renderer.render", "label_map", _mirrored_label),),
        ("tests/test_sides.py",),
    ),
    "web GET of any file": Fault(
        "the page serves any file of the machine",
        (P("renderer.app.web", "Handler.do_GET", _serve_any_file),),
        ("tests/test_web_paths.py",),
    ),
    "resume restarts at step 0": Fault(
        "a resumed training does all its steps again",
        (P("train.run.loop", "TrainingRun.resume", _resume_from_zero),),
        ("tests/test_resume_work.py",),
    ),
    "validation frames in training": Fault(
        "validation scores of frames the renderer learned",
        (P("train.renderer_training.data", "DancerFrames.split", _validation_trained_on),),
        ("tests/test_splits.py",),
    ),
    # More of the same kinds.
    "sides relabelled in the renderer": Fault(
        "each arm wears the other's colours",
        (P("renderer.render", "label_map", _sides_relabelled),),
        ("tests/test_sides.py",),
    ),
    "generator validation in training": Fault(
        "the generator's validation songs are trained on",
        (P("train.data.datasets", "load_synthetic", _synthetic_train_gets_everything),),
        ("tests/test_splits.py",),
    ),
    "renderer holds every frame": Fault(
        "a long song runs out of memory",
        (P("renderer.render", "Renderer.render", _holds_every_frame),),
        ("tests/test_render_memory.py",),
    ),
}

_installed: set[str] = set()


def install_named(names: str) -> None:
    """Plant the faults named (comma-separated) in this process, each once."""
    for name in (n.strip() for n in names.split(",")):
        if not name or name in _installed:
            continue
        if name not in FAULTS:
            raise KeyError(f"no planted fault {name!r}; known: {', '.join(FAULTS)}")
        install(list(FAULTS[name].patches))
        _installed.add(name)
