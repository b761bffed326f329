"""A dance generated forward in time from causal music features (``generator.live_music``).

The shipped decoder is a Bi-LSTM over whole clips, so it cannot run one frame at a time.
Live, a clip is generated again on every step over the music received so far, from its
start ``s`` up to the audio's edge: frames ``[c, c + hop)`` are taken from it, ``lookahead``
frames short of the edge, so that each frame the viewer sees had that much music after it.
The backward LSTM of a frame ``lookahead`` frames from a clip's end sees what the last
frames of an offline song see.

- Continuity: each regeneration differs a little from the last (it has heard more music);
  the offset between the frame already shown and the new clip at that frame decays
  exponentially (e-fold in ``FADE_FRAMES``), so no frame jumps. Exponential because the fade
  starts afresh every tick: a half cosine restarted every 3 frames never leaves its flat top,
  so the shown dance kept ~96 % of every past offset, wandered from the clips it was made of,
  and spread 1.7-2.1x the offline dance's (0.97-1.07x with this fade).
- Hand-over: a clip stops growing at the model's window; the next starts at the stillest
  shown frame of the last ``2 * overlap`` (the offline seam rule), from that pose through the
  initial-pose VAE encoder, with a new noise draw: the offline long-term generation, in time.
- Feet: the body rests on its lower foot over the recent frames and the look-ahead, then the
  offline foot step's machine (``generator.feet.FootStepper``) runs on over the new frames,
  its state kept between ticks, so a foot stands and steps as offline (a step's landing is
  taken from the look-ahead). A file without a foot step gets the foot lock
  (``plant_feet``) over that window. Bones are put back to the first clip's lengths first,
  then swung out from the style's home pose as offline (``generator.amplitude``).
- Travel: each step pulls the hips a little toward where the dance began, only while they move
  (``home_pull`` of the model, spread over a window), so the dancer does not wander off.

``step(features)`` returns the new body-centred poses (n, 21, 2); ``to_pixels`` maps them
into a frame as ``DanceGenerator.generate`` does.
"""

from __future__ import annotations

import numpy as np
import torch

from generator.amplitude import ONSET_S, widen
from generator.contract.skeleton import J, N_JOINTS, TORSO_TO_HEIGHT
from generator.feet import STEP_CONTACT, FootStepper, apply_steps, ground_feet, plant_feet
from generator.model import KINEMATIC_TREE, bone_directions, bone_lengths, forward_kinematics
from generator.sampling import DanceGenerator, mirror_normalized

FADE_FRAMES = 8  # the offset between the shown frame and a new regeneration decays e-fold in this
FEET_CONTEXT = 180  # shown frames the foot step looks back over (its ground line: 6 s)
TORSO_BONE = KINEMATIC_TREE.index((J["mid_hip"], J["neck"]))


class LiveDancer:
    """Forward-in-time dance of a ``DanceGenerator`` in a style, ``hop`` frames a step."""

    def __init__(self, generator: DanceGenerator, style="hiphop", seed: int = 0, lookahead: int = 6, hop: int = 3):
        self.gen = generator
        self.model = generator.model
        self.cfg = generator.cfg
        self.window = int(self.cfg.window)
        self.overlap = int(generator.overlap)
        self.lookahead, self.hop = int(lookahead), int(hop)
        self.c_s, self.style_label = generator._resolve(style)
        self.style = torch.from_numpy(np.asarray(self.c_s, np.float32))[None]
        self.mirror = int(seed) % 2 == 1
        self._noise_gen = torch.Generator().manual_seed(int(seed) // 2)
        gen = torch.Generator().manual_seed(int(seed))
        with torch.inference_mode():
            self._z = torch.randn((1, self.cfg.z_init), generator=gen)
            lengths = bone_lengths(self.model.pose_vae.decode(self._z)) if self.cfg.kinematic else None
            if lengths is not None:  # the body's proportions from the draw, its height 1 (as offline)
                lengths = lengths * (1.0 / TORSO_TO_HEIGHT) / lengths[..., TORSO_BONE : TORSO_BONE + 1]
        self.lengths = lengths
        self.slide = generator.foot_slide_for(self.c_s)
        step = generator.foot_step_for(self.c_s)
        self.amplitude = generator.amplitude_for(self.c_s)
        self.stepper = None if step is None else FootStepper(step, self.cfg.fps)
        self._toe_hold: list = [None, None]
        self._last_grounded = None  # the last shown frame, on its feet but before the foot step
        self._noise = self._draw_noise()
        self.clip_start = 0
        self.raw = np.zeros((0, 2 * N_JOINTS), np.float32)  # shown frames, before feet and fades
        self.shown = np.zeros((0, 2 * N_JOINTS), np.float32)  # shown frames, as shown
        self.placed = np.zeros((0, 2 * N_JOINTS), np.float32)  # shown frames, pulled home, before feet
        self._shift = 0.0  # sideways pull home, accumulated
        self.seams: list[int] = []
        self._old = None  # (first frame, the previous clip's continuation) after a hand-over

    @property
    def done(self) -> int:
        """Frames generated so far."""
        return len(self.shown)

    def _draw_noise(self):
        return self.model.draw_noise(1, self._noise_gen) if self.cfg.z_noise else None

    def ready(self, n_features: int) -> int:
        """How many new frames a step can give with ``n_features`` rows of music (a multiple of hop)."""
        free = n_features - self.lookahead - self.done
        return max(0, free // self.hop * self.hop)

    @torch.inference_mode()
    def step(self, features: np.ndarray, n: int | None = None) -> np.ndarray:
        """``features``: standardised (T, 36) rows of all music so far. Returns the next
        ``n`` (default ``ready``) body-centred poses (n, 21, 2)."""
        n = self.ready(len(features)) if n is None else int(n)
        if n <= 0:
            return np.zeros((0, N_JOINTS, 2), np.float32)
        c = self.done
        edge = min(len(features), c + n + self.lookahead)
        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # small sequential ops (as DanceGenerator)
        try:
            clip = self._clip(features, edge)
            if c > 2 * self.overlap and self._time_to_hand_over(clip, c, n):
                # the old clip's continuation as it would have been shown: with its offset fading
                old = clip[c - self.clip_start : c - self.clip_start + self.overlap]
                old = old + _fade(len(old))[:, None] * (self.raw[c - 1] - clip[c - 1 - self.clip_start])
                self._hand_over(c - 1)
                self._old = (c, old)
                clip = self._clip(features, edge)
        finally:
            torch.set_num_threads(threads)
        new_raw = clip[c - self.clip_start : c - self.clip_start + n].copy()
        ahead = clip[c - self.clip_start + n :]
        if c > 0:  # fade out the jump between the last shown frame and this regeneration
            offset = self.raw[c - 1] - clip[c - 1 - self.clip_start]
            fade = _fade(n + len(ahead))[:, None]
            new_raw += fade[:n] * offset
            ahead = ahead + fade[n:] * offset
        if self._old is not None:  # after a hand-over, cross-fade from the old clip's continuation
            start, old = self._old
            k = np.arange(c, c + n) - start
            m = len(old)
            w = (0.5 - 0.5 * np.cos(np.pi * np.clip(k + 1, 0, m) / m))[:, None].astype(np.float32)
            inside = k < m
            new_raw[inside] = (1 - w[inside]) * old[k[inside]] + w[inside] * new_raw[inside]
            if c + n >= start + m:
                self._old = None
        placed, placed_ahead = self._pull_home(new_raw, ahead)
        shown = self._finish(placed, placed_ahead)
        self.raw = np.concatenate([self.raw, new_raw])
        self.placed = np.concatenate([self.placed, placed])
        self.shown = np.concatenate([self.shown, shown])
        out = shown.reshape(n, N_JOINTS, 2)
        return mirror_normalized(out) if self.mirror else out

    def _clip(self, features: np.ndarray, edge: int) -> np.ndarray:
        """The clip from ``clip_start``, always a whole window: the model draws its moves per
        fixed share of a clip, so a clip that grew frame by frame would change its moves as it
        grew. Music past ``edge`` (not yet heard) is the last bar heard, repeated."""
        heard = features[self.clip_start : edge]
        music = continue_music(heard, self.window)
        music = torch.from_numpy(np.ascontiguousarray(music, np.float32))[None]
        return self.model.generate_clip(music, self.style, self._z, self.lengths, self._noise)[0].numpy()

    def _time_to_hand_over(self, clip: np.ndarray, c: int, n: int) -> bool:
        """In the clip's last stretch (2 * overlap before the frames it can give run out), hand
        over at the last shown frame once it is the stillest of the stretch left (offline seams
        sit at the stillest frame too, where a fresh start does not show); at the latest when
        the clip would run out."""
        last = self.clip_start + self.window - self.lookahead  # frames past this lack a whole look-ahead
        if c + n > last:
            return True
        if c + n <= last - 2 * self.overlap:
            return False
        s = self.clip_start
        poses = np.concatenate([self.raw[c - 2 : c], clip[c - s : last - s]])
        motion = np.abs(np.diff(poses, axis=0)).max(-1)  # motion[0]: into frame c - 1
        return int(np.argmin(motion)) == 0

    def _hand_over(self, s: int) -> None:
        """The next clip starts at shown frame ``s``, from its pose through the VAE encoder and
        with a new noise draw (the offline hand-over)."""
        self._z = self.model.pose_vae.encode(torch.from_numpy(self.raw[s : s + 1]))[0]
        self._noise = self._draw_noise()
        self.clip_start = s
        self.seams.append(s)

    def _pull_home(self, frames: np.ndarray, ahead: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``frames`` and the look-ahead moved sideways toward the first frame's hips: each
        frame takes about ``home_pull`` / window of the hips' offset from home, only while the
        hips move (a body standing still stays put, so planted feet do not slide)."""
        pull = float(self.gen.home_pull)
        hip_x = 2 * J["mid_hip"]
        placed = frames.copy()
        if pull > 0 and self.done > 0:
            home = self.placed[0, hip_x]
            prev = self.raw[-1, hip_x : hip_x + 2]
            for i in range(len(frames)):
                step = float(np.hypot(*(frames[i, hip_x : hip_x + 2] - prev)))
                prev = frames[i, hip_x : hip_x + 2]
                offset = frames[i, hip_x] + self._shift - home
                self._shift -= pull * offset * min(1.0, step / 0.01) / self.window
                placed[i, 0::2] += np.float32(self._shift)
        ahead = ahead.copy()
        ahead[:, 0::2] += np.float32(self._shift)
        return placed, ahead

    def _finish(self, new_raw: np.ndarray, ahead: np.ndarray) -> np.ndarray:
        """Bones to length, feet planted over recent + new + look-ahead frames, and continuity
        with the last shown frame."""
        n = len(new_raw)
        back = self.placed[-FEET_CONTEXT:]
        span = np.concatenate([back, new_raw, ahead]).astype(np.float32)
        if self.lengths is not None:
            flat = torch.from_numpy(span)[None]
            hip = flat.unflatten(-1, (N_JOINTS, 2))[:, :, J["mid_hip"]]
            span = forward_kinematics(hip, bone_directions(flat), self.lengths)[0].numpy().reshape(len(span), -1)
        if self.amplitude is not None:  # over recent frames and the clip's own continuation, as offline
            onset, first = int(round(ONSET_S * self.cfg.fps)), self.done - len(back)
            span = widen(span.reshape(-1, N_JOINTS, 2), self.amplitude, self.cfg.fps, onset, first).reshape(
                len(span), -1
            )
        if self.gen.pin_feet and self.stepper is not None:
            return self._step(span, len(back), n)
        if self.gen.pin_feet and len(span) >= 8:
            span = plant_feet(span.reshape(-1, N_JOINTS, 2), self.cfg.fps, self.slide)
            span = np.asarray(span, np.float32).reshape(-1, 2 * N_JOINTS)
        new = span[len(back) : len(back) + n]
        if len(self.shown):  # the foot step over a moved window may differ at the last shown frame
            offset = self.shown[-1] - span[len(back) - 1]
            fade = (0.5 + 0.5 * np.cos(np.pi * np.arange(1, n + 1) / (n + 6)))[:, None].astype(np.float32)
            new = new + fade * offset
        return new.astype(np.float32)

    def _step(self, span: np.ndarray, first: int, n: int) -> np.ndarray:
        """Frames [first, first + n) of ``span`` (recent shown frames, new, look-ahead) on their
        feet, continuous with the last shown frame, then stepped by the kept machine."""
        kp = ground_feet(span.reshape(-1, N_JOINTS, 2), self.cfg.fps)
        if self._last_grounded is not None:  # the floor found over a moved window may differ at the last shown frame
            offset = self._last_grounded - kp[first - 1]
            fade = 0.5 + 0.5 * np.cos(np.pi * np.arange(1, len(kp) - first + 1) / (n + 6))
            kp[first:] += np.where(np.arange(len(kp) - first) < n + 6, fade, 0.0)[:, None, None] * offset
        self._last_grounded = kp[first + n - 1].copy()
        apply_steps(kp, first, first + n, self.stepper, self.cfg.fps, STEP_CONTACT, self._toe_hold)
        return kp[first : first + n].reshape(n, -1).astype(np.float32)

    def to_pixels(self, poses: np.ndarray, size=(256, 256)) -> np.ndarray:
        """Body-centred poses -> pixels of a ``size`` frame (the generator's layout)."""
        centre, scale = self.gen._pixel_frame(size)
        return (np.asarray(poses, np.float32) * scale + centre).astype(np.float32)


def _fade(n: int) -> np.ndarray:
    """The share of the offset kept by each of the ``n`` frames after the last shown one."""
    return np.exp(-np.arange(1, n + 1) / FADE_FRAMES).astype(np.float32)


def continue_music(rows: np.ndarray, length: int) -> np.ndarray:
    """``rows`` (T, 36) extended to ``length`` rows by repeating its last bar (four beats, the
    beat period read from its beat flags; two seconds where it flags too few): a guess at the
    music not heard yet that keeps its beat, loudness and timbre."""
    from generator.contract.constants import BEAT

    rows = np.asarray(rows, np.float32)
    if len(rows) >= length:
        return rows[:length]
    beats = np.flatnonzero(rows[:, BEAT] > 0.5)
    gaps = np.diff(beats[-9:])
    period = int(np.median(gaps)) if len(gaps) >= 2 else 15
    bar = min(len(rows), 4 * max(8, period))
    if bar == 0:
        return np.zeros((length, rows.shape[1]), np.float32)
    loop = rows[-bar:]
    reps = -(-(length - len(rows)) // len(loop))
    return np.concatenate([rows, np.tile(loop, (reps, 1))])[:length]
