"""Inference: ``DanceGenerator.generate(music, style=..., seed=...)`` for any length.

A song is cut into clips of the model's window. Each clip after the first takes over at
the stillest frame of the previous clip's last ``2 * overlap`` frames, starting from the
pose generated there passed through the initial-pose VAE encoder (section 4.1); the small
offset left is faded out (over ``2 * overlap`` frames) and the previous clip's continuation
cross-faded in (over ``overlap`` frames), so seams do not jump. Each clip picks up where the
last one left the hips, so over a song the clips' travel adds up like a random walk; with
``home_pull`` > 0 each clip takes that fraction of the hip's offset from where the song began
back home, moved in step with the clip's own hip motion, mostly its steps toward home (none
while the hips are still, so planted feet do not slide). Memory stays flat in the song's length (one clip at a time)."""

from __future__ import annotations

import dataclasses

import os
from pathlib import Path

import numpy as np
import torch

from generator.contract.constants import FPS
from generator.contract.errors import InputError
from generator.model import (
    KINEMATIC_TREE,
    DanceModel,
    GeneratorConfig,
    bone_directions,
    bone_lengths,
    forward_kinematics,
)
from generator.music import FeatureStats, Music, music_features
from generator.contract.poses import PoseSequence
from generator.contract.skeleton import J, MIRROR, N_JOINTS, TORSO_TO_HEIGHT
from generator.amplitude import ONSET_S, Amplitude, mix, widen
from generator.feet import DEFAULT_FOOT_SLIDE, FootStep, plant_feet, step_feet
from generator.style import style_embedding
from generator.contract.config_check import build_checked
from generator.contract.weights import load_into, load_weights, save_weights

KIND = "generator"
DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "default.safetensors"
# Where a body-centred pose sits in a frame: centre as a fraction of (width, height) and body
# height as a fraction of the frame height (measured from the training dances when known).
DEFAULT_LAYOUT = {"centre": [0.5, 0.55], "height": 0.7}
# Frames over which a new clip is cross-faded in from the previous one; the offset left at the
# hand-over fades over twice as many. A cross-fade averages two dances, and an average of two
# dances has no stop where only one of them stops: at 24 frames (two beats at 150 BPM, on every
# 3.2 s clip) the stops on the beat were blurred away (BAS 0.84 on two real songs, 0.92-1.00 at
# 12). An offset faded over 12 frames made a dance's seams faster than its own moves; over 24
# they are not (docs/generator.md).
SEAM_OVERLAP = 12
# How much of the home pull rides on steps that do not go toward home (see DanceGenerator._pull_home).
HOME_PULL_ANY_STEP = 0.1
TORSO_BONE = KINEMATIC_TREE.index((J["mid_hip"], J["neck"]))
# each KINEMATIC_TREE bone's mirror twin (itself for the spine and head)
MIRROR_BONES = [KINEMATIC_TREE.index((MIRROR[a], MIRROR[b])) for a, b in KINEMATIC_TREE]


def mirror_normalized(poses: np.ndarray) -> np.ndarray:
    """Left-right mirror image of body-centred poses (..., 21, 2) or (..., 42): x -> -x, and
    left and right joints swapped."""
    p = np.asarray(poses, np.float32)
    flat = p.shape[-1] == 2 * N_JOINTS
    j = p.reshape(*p.shape[:-1], N_JOINTS, 2) if flat else p
    out = j[..., MIRROR, :].copy()
    out[..., 0] *= -1
    return out.reshape(p.shape)


def _style_table(path, extra: dict, key: str, fields: set, n_styles: int, whole: bool = False) -> dict | None:
    """The per-style table ``key`` of a generator file's metadata (its values' types are the
    weights schema's): keys among ``fields`` (all of them if ``whole``), one entry a style;
    None where the file has none."""
    table = extra.get(key)
    if table is None:
        return None
    if not set(table) <= fields or (whole and set(table) != fields):
        raise InputError(path, f"{key} names {sorted(table)}; expected {'' if whole else 'some of '}{sorted(fields)}")
    if any(len(v) != n_styles for v in table.values()):
        raise InputError(path, f"{key} must hold one entry a style ({n_styles} styles)")
    return table


def save_generator(
    path,
    model: DanceModel,
    stats: FeatureStats,
    style_names: list[str],
    style_means: np.ndarray,
    layout: dict | None = None,
    extra: dict | None = None,
    dtype: torch.dtype | None = None,
) -> None:
    """One safetensors file: model weights, feature standardisation, per-style mean embeddings."""
    tensors = {f"model.{k}": v for k, v in model.state_dict().items()}
    tensors.update(stats.to_tensors())
    tensors["style_means"] = torch.as_tensor(np.asarray(style_means, np.float32).reshape(len(style_names), -1))
    cfg = model.cfg.to_dict()
    cfg["styles"] = list(style_names)
    meta = {"styles": list(style_names), "layout": layout or DEFAULT_LAYOUT}
    meta.update(extra or {})
    save_weights(path, tensors, KIND, cfg, meta, dtype=dtype)


class DanceGenerator:
    def __init__(
        self,
        model: DanceModel,
        stats: FeatureStats,
        style_names: list[str],
        style_means: np.ndarray,
        layout: dict | None = None,
        source: str = "<memory>",
        overlap: int = SEAM_OVERLAP,
        foot_slide: list[float] | None = None,
        foot_step: dict | None = None,
        amplitude: dict | None = None,
    ):
        self.model = model.eval()
        self.cfg: GeneratorConfig = model.cfg
        self.stats = stats
        self.style_names = list(style_names)
        self.style_means = np.asarray(style_means, np.float32)
        self.layout = dict(layout or DEFAULT_LAYOUT)
        self.pin_feet = True
        # per style: how fast (body heights/s) its real dancers' weight-bearing feet slide
        self.foot_slide = None if foot_slide is None else np.asarray(foot_slide, np.float64)
        # per style: how its feet stand and step (FootStep fields -> one value a style), fit to its real dancers
        self.foot_step = None if foot_step is None else {k: np.asarray(v, np.float64) for k, v in foot_step.items()}
        # per style: how far and how fast its bones swing about its home pose, fit to its teacher
        self.amplitude = None if amplitude is None else {k: np.asarray(v, np.float64) for k, v in amplitude.items()}
        self.source = source
        self.overlap = int(overlap)
        self.home_pull = float(model.cfg.home_pull)

    # --- loading --------------------------------------------------------------------
    @classmethod
    def from_pretrained(cls, path: str | os.PathLike | None = None) -> "DanceGenerator":
        """Load a generator file; ``None`` = the shipped default model."""
        path = DEFAULT_WEIGHTS if path is None else Path(path)
        tensors, config, extra = load_weights(path, KIND)
        cfg = GeneratorConfig.from_dict(config)
        model = build_checked(
            path, lambda: DanceModel(cfg), {k[6:]: v for k, v in tensors.items() if k.startswith("model.")}
        )
        load_into(model, {k[6:]: v for k, v in tensors.items() if k.startswith("model.")}, path)
        try:
            stats = FeatureStats.from_tensors(tensors)
            names = list(extra.get("styles", cfg.styles))
            means = tensors["style_means"].float().numpy()
        except KeyError as err:
            raise InputError(path, f"generator file lacks {err}") from None
        if means.shape != (len(names), cfg.d_model):
            raise InputError(path, f"style_means has shape {tuple(means.shape)} for {len(names)} styles")
        slide = extra.get("foot_slide")
        if slide is not None and len(slide) != len(names):
            raise InputError(path, f"foot_slide has {len(slide)} entries for {len(names)} styles")
        fields = {f.name for f in dataclasses.fields(FootStep)}
        step = _style_table(path, extra, "foot_step", fields, len(names))
        amplitude = _style_table(path, extra, "amplitude", {"slow", "fast", "home"}, len(names), whole=True)
        return cls(
            model,
            stats,
            names,
            means,
            extra.get("layout"),
            str(path),
            foot_slide=slide,
            foot_step=step,
            amplitude=amplitude,
        )

    @property
    def styles(self) -> list[str]:
        return list(self.style_names)

    # --- style ----------------------------------------------------------------------
    def style_embedding(self, style="hiphop") -> np.ndarray:
        """c_s (d_model,) for a style name, mix string, reference PoseSequence / .npz path or
        raw prototype weights (d_w numbers)."""
        return self._resolve(style)[0]

    def _resolve(self, style):
        return style_embedding(
            style, self.style_names, self.style_means, self.model.style_producer, self.cfg.window, self.cfg.fps
        )

    # --- poses <-> pixels -----------------------------------------------------------
    def _pixel_frame(self, size) -> tuple[np.ndarray, float]:
        w, h = size
        centre = np.asarray(self.layout["centre"], np.float32) * np.asarray([w, h], np.float32)
        return centre, float(self.layout["height"]) * h

    def _init_latent(self, init_pose, size, gen: torch.Generator, mirror: bool = False) -> torch.Tensor:
        vae = self.model.pose_vae
        if init_pose is None:
            return torch.randn((1, self.cfg.z_init), generator=gen)
        if isinstance(init_pose, PoseSequence):
            init_pose = init_pose.keypoints[0]
        kp = np.asarray(init_pose, np.float32)
        if kp.shape != (N_JOINTS, 2) or not np.isfinite(kp).all():
            raise InputError(None, f"init_pose must be ({N_JOINTS}, 2) finite pixel coordinates, got {kp.shape}")
        centre, scale = self._pixel_frame(size)
        normed = (kp - centre) / scale
        if mirror:
            normed = mirror_normalized(normed)
        return vae.encode(torch.from_numpy(normed.reshape(1, -1)))[0]

    # --- generation -----------------------------------------------------------------
    def _features(self, music) -> np.ndarray:
        if isinstance(music, Music):
            feats = music_features(music)
        else:
            feats = np.asarray(music, np.float32)
        if feats.ndim != 2 or feats.shape[1] != self.cfg.n_features or len(feats) == 0:
            raise InputError(
                None, f"music features must have shape (T, {self.cfg.n_features}) with T > 0, got {feats.shape}"
            )
        if not np.isfinite(feats).all():
            raise InputError(None, "music features contain NaN or infinite values")
        return self.stats.apply(feats)

    def _next_start(self, out: np.ndarray, start: int, stop: int) -> int:
        """Where the next clip takes over: the stillest frame of the previous clip's last
        stretch (motion graphs cut at low velocity, so the hand-over does not show)."""
        lo, hi = max(start + 1, stop - 2 * self.overlap), max(start + 1, stop - self.overlap)
        if hi <= lo:
            return hi
        motion = np.abs(out[lo : hi + 1] - out[lo - 1 : hi]).max(-1)  # frame s-1 -> s
        return lo + int(np.argmin(motion))

    def _pull_home(self, clip: np.ndarray, first: np.ndarray, here: np.ndarray) -> None:
        """Move ``clip`` (T, 42) sideways in place by ``home_pull`` x the mid hip's sideways offset
        from the song's first frame ``first`` at the clip's start ``here``. The move rides on the
        clip's own hip motion, mostly on its steps toward home (which go a little further; damping
        the steps away cost the hips a tenth of their speed): a body standing still stays put, so
        planted feet do not slide. Only x: the hips' height is the bounce and the knees, not travel."""
        hip_x = 2 * J["mid_hip"]
        offset = here[hip_x] - first[hip_x]
        step = np.diff(clip[:, hip_x : hip_x + 2], axis=0)
        # toward home, and a tenth on every step, so a clip that only steps away still takes its share
        carry = np.maximum(0.0, -np.sign(offset) * step[:, 0]) + HOME_PULL_ANY_STEP * np.linalg.norm(step, axis=-1)
        if len(carry) == 0 or carry.sum() <= 1e-9:
            return
        share = np.concatenate([[0.0], np.cumsum(carry) / carry.sum()])  # 0 -> 1 over the clip
        clip[:, 0::2] -= (self.home_pull * offset * share)[:, None].astype(np.float32)

    def _style_weights(self, c_s: np.ndarray) -> np.ndarray:
        """The convex mix of style means nearest to ``c_s`` (non-negative least squares with
        the weights summing to one): a named style is itself, a mix its mix, a reference its
        neighbours."""
        from scipy.optimize import nnls

        A = np.vstack([self.style_means.T.astype(np.float64), 10.0 * np.ones(len(self.style_means))])
        w, _ = nnls(A, np.concatenate([np.asarray(c_s, np.float64), [10.0]]))
        return w / max(w.sum(), 1e-9)

    def foot_slide_for(self, c_s: np.ndarray) -> float:
        """The foot-slide speed for a style embedding (files without a foot step): the styles'
        own, weighted by ``_style_weights``."""
        if self.foot_slide is None:
            return DEFAULT_FOOT_SLIDE
        return float((self._style_weights(c_s) * self.foot_slide).sum())

    def foot_step_for(self, c_s: np.ndarray) -> FootStep | None:
        """The foot step for a style embedding: each field the styles' values weighted by
        ``_style_weights``; None for a file that has none (it gets the older foot lock)."""
        if self.foot_step is None:
            return None
        w = self._style_weights(c_s)
        return FootStep(**{k: float((w * v).sum()) for k, v in self.foot_step.items()})

    def amplitude_for(self, c_s: np.ndarray) -> Amplitude | None:
        """How a style embedding's dance swings about its home pose (the styles' gains and home
        poses mixed by ``_style_weights``); None for a file that has none."""
        if self.amplitude is None:
            return None
        return mix(self.amplitude, self._style_weights(c_s))

    @torch.inference_mode()
    def generate_normalized(
        self, features: np.ndarray, c_s: np.ndarray, seed: int = 0, init_pose=None, size=(256, 256)
    ) -> tuple[np.ndarray, list[int]]:
        """(T, 36) standardised features -> ((T, 21, 2) body-centred poses, seam frames).

        Each clip after the first starts at a seam frame s from the pose already generated
        there (through the VAE encoder); whatever offset remains between that pose and the
        new clip's first pose is faded out over ``2 * overlap`` frames, and the previous clip's
        own continuation is cross-faded into the new clip over ``overlap`` frames.

        An odd ``seed`` dances the mirror image (the other side leads): the model is trained
        on mirrored dances as often as on the originals, so both are its dances, but for one
        music it picks one side. A given ``init_pose`` still starts the dance: the model
        dances from its mirror image, and the result is mirrored back."""
        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # small sequential ops: extra threads only add sync cost (~30x slower)
        try:
            mirror = int(seed) % 2 == 1
            out, seams = self._generate_clips(features, c_s, seed, init_pose, size, mirror)
            amplitude = self.amplitude_for(c_s)
            if amplitude is not None:  # swings as wide and as quick as its teacher's, from its first pose
                out = widen(out, amplitude, self.cfg.fps, int(round(ONSET_S * self.cfg.fps)))
            if self.pin_feet:  # the body rests on a foot; feet stand and step as the style's dancers' do
                step = self.foot_step_for(c_s)
                out = (
                    step_feet(out, self.cfg.fps, step)
                    if step is not None
                    else plant_feet(out, self.cfg.fps, self.foot_slide_for(c_s))
                ).astype(np.float32)
            return (mirror_normalized(out) if mirror else out), seams
        finally:
            torch.set_num_threads(threads)

    def _generate_clips(self, features, c_s, seed, init_pose, size, mirror=False):
        gen = torch.Generator().manual_seed(int(seed))
        # the noise (which of its dances the model dances) is seed // 2's: a seed and its mirror share it
        noise_gen = torch.Generator().manual_seed(int(seed) // 2)
        T, W = len(features), self.cfg.window
        style = torch.from_numpy(np.asarray(c_s, np.float32))[None]
        out = np.zeros((T, 2 * N_JOINTS), np.float32)
        z = self._init_latent(init_pose, size, gen, mirror)
        # A kinematic model keeps the first clip's bones for the whole song.
        lengths = bone_lengths(self.model.pose_vae.decode(z)) if self.cfg.kinematic else None
        if lengths is not None and init_pose is None:
            # A drawn pose picks the dancer's proportions, not its size: the body is scaled to
            # height 1 as normalize measures it (the VAE's draws shrink and grow by up to 20 %),
            # and a bone is as long as its mirror twin (a draw's left and right differ by chance).
            lengths = lengths * (1.0 / TORSO_TO_HEIGHT) / lengths[..., TORSO_BONE : TORSO_BONE + 1]
            lengths = 0.5 * (lengths + lengths[..., MIRROR_BONES])
        start, seams, prev_stop = 0, [], 0
        while True:
            stop = min(T, start + W)
            if start > 0:
                z = self.model.pose_vae.encode(torch.from_numpy(out[start : start + 1]))[0]
            music = torch.from_numpy(features[start:stop])[None]
            noise = self.model.draw_noise(1, noise_gen) if self.cfg.z_noise else None
            clip = self.model.generate_clip(music, style, z, lengths, noise)[0].numpy()
            if start > 0:
                n = min(2 * self.overlap, len(clip))  # the offset fades slowly (no catch-up) and blurs no stop
                fade = (0.5 + 0.5 * np.cos(np.pi * np.arange(n) / n))[:, None]  # 1 -> 0
                clip[:n] += fade * (out[start] - clip[0])
                # ... and cross-fade from the previous clip's own continuation.
                m = min(self.overlap, prev_stop - start, len(clip))
                w = (0.5 - 0.5 * np.cos(np.pi * np.arange(m) / m))[:, None]  # 0 -> 1
                clip[:m] = (1 - w) * out[start : start + m] + w * clip[:m]
            if start > 0 and self.home_pull > 0:
                self._pull_home(clip, out[0], out[start])
            out[start:stop] = clip
            prev_stop = stop
            if stop >= T:
                break
            start = self._next_start(out, start, stop)
            seams.append(start)
        if lengths is not None and seams:  # the fades blend joints: put the bones back to length
            flat = torch.from_numpy(out)[None]
            hip = flat.unflatten(-1, (N_JOINTS, 2))[:, :, J["mid_hip"]]
            out = forward_kinematics(hip, bone_directions(flat), lengths)[0].numpy()
        return out.reshape(T, N_JOINTS, 2), seams

    def generate(
        self,
        music: Music | np.ndarray,
        style="hiphop",
        seed: int = 0,
        init_pose=None,
        size: tuple[int, int] = (256, 256),
        fps: float = FPS,
    ) -> PoseSequence:
        """Dance poses in pixels of a ``size`` (width, height) frame for music of any length.

        ``music``: a ``Music`` or its (T, 36) features (one row per 1/30 s). ``style``: a
        name in ``.styles``, a mix "hiphop:0.7,jazz:0.3", a reference PoseSequence or
        .npz path, or d_w prototype weights. ``init_pose``: (21, 2) pixels or a
        PoseSequence (its first pose); None samples one from the VAE prior with ``seed``.
        """
        feats = self._features(music)
        c_s, label = self._resolve(style)
        normed, seams = self.generate_normalized(feats, c_s, seed, init_pose, size)
        centre, scale = self._pixel_frame(size)
        kp = normed * scale + centre
        seq = PoseSequence(
            kp.astype(np.float32),
            np.ones(kp.shape[:2], np.float32),
            self.cfg.fps,
            size,
            style=label,
            meta={"generator": self.source, "seed": int(seed), "style": label, "seams": seams},
        )
        if abs(fps - self.cfg.fps) > 1e-6:
            seq = seq.resample(fps)
        return seq
