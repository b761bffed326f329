"""Follow one dancer through a video: choose the person, track them frame to frame without
switching to anyone else, label each frame (found, gap filled, long gap, poor pose), and
smooth the joints' jitter with a One Euro filter.

Identity is held by two cues: motion continuity (a new pose must lie close to the last
one, relative to body height) and appearance (a colour histogram of the torso, which
tells apart two people who touch or cross).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from tqdm import tqdm

from generator.contract.errors import InputError
from generator.contract.skeleton import J

from renderer.detect.backends import Avoid, OpenPoseJsonBackend, Person, PoseBackend, pose_box, square_around
from renderer.video import read_video

CORE_JOINTS = np.array(
    [
        J[n]
        for n in (
            "nose",
            "neck",
            "r_shoulder",
            "r_elbow",
            "r_wrist",
            "l_shoulder",
            "l_elbow",
            "l_wrist",
            "mid_hip",
            "r_hip",
            "r_knee",
            "r_ankle",
            "l_hip",
            "l_knee",
            "l_ankle",
        )
    ]
)
TORSO = [J["r_shoulder"], J["l_shoulder"], J["l_hip"], J["r_hip"]]


@dataclass
class TrackConfig:
    min_confidence: float = 0.3  # a joint below this counts as missing
    search_scale: float = 1.6  # the crop searched around the last box, times its longer side
    max_jump: float = 0.25  # median joint move between frames, in body heights
    max_appearance: float = 0.55  # Bhattacharyya distance of torso colours to the track's
    lost_after: int = 10  # missing this many frames: search the whole frame again
    seed_frames: int = 6  # frames with people looked at to choose the dancer
    avoid_frames: int = 12  # paint out someone mistaken for the dancer this long


def box_height(box) -> float:
    return max(box[3] - box[1], box[2] - box[0], 1.0)


def torso_histogram(frame: np.ndarray, person: Person, min_conf: float = 0.2) -> np.ndarray | None:
    """Normalized HSV histogram of the torso quadrilateral (shoulders to hips)."""
    kp, cf = person
    if (cf[TORSO] < min_conf).any():
        return None
    quad = kp[TORSO]
    x0, y0 = np.floor(quad.min(0)).astype(int)
    x1, y1 = np.ceil(quad.max(0)).astype(int) + 1
    h, w = frame.shape[:2]
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if x1 - x0 < 3 or y1 - y0 < 3:
        return None
    patch = np.ascontiguousarray(frame[y0:y1, x0:x1])
    mask = np.zeros(patch.shape[:2], np.uint8)
    cv2.fillConvexPoly(mask, np.round(quad - (x0, y0)).astype(np.int32), 1)
    if mask.sum() < 9:
        return None
    hsv = cv2.cvtColor(patch, cv2.COLOR_RGB2HSV)
    hist = cv2.calcHist([hsv], [0, 1, 2], mask, [8, 4, 6], [0, 180, 0, 256, 0, 256]).reshape(-1)
    return (hist / max(hist.sum(), 1e-6)).astype(np.float32)


def appearance_distance(a: np.ndarray | None, b: np.ndarray | None) -> float:
    if a is None or b is None:
        return 0.0  # no evidence either way
    return float(cv2.compareHist(a, b, cv2.HISTCMP_BHATTACHARYYA))


def pose_distance(a: Person, b: Person, min_conf: float) -> float:
    """Median distance of the joints both poses have, in units of b's box height."""
    both = (a.confidence >= min_conf) & (b.confidence >= min_conf)
    box = pose_box(b.keypoints, b.confidence, min_conf)
    if both.sum() < 4 or box is None:
        return np.inf
    d = np.linalg.norm(a.keypoints[both] - b.keypoints[both], axis=-1)
    return float(np.median(d) / box_height(box))


def link_tracks(detections: list[list[Person]], cfg: TrackConfig) -> list[list[tuple[int, Person]]]:
    """Greedy frame-to-frame linking of every person (by pose distance) into tracks; a
    track unseen for a while may be picked up again, with a looser bound the longer it was
    away (a dancer who is back where they left off)."""
    tracks: list[list[tuple[int, Person]]] = []
    for t, people in enumerate(detections):
        pairs = []
        for k, tr in enumerate(tracks):
            away = t - tr[-1][0] - 1
            bound = min(2 * cfg.max_jump * (1 + 0.2 * away), 1.0)
            for i, p in enumerate(people):
                d = pose_distance(p, tr[-1][1], cfg.min_confidence)
                if d < bound:
                    pairs.append((d + 0.01 * away, i, k))
        used_p, used_t = set(), set()
        for _, i, k in sorted(pairs):
            if i not in used_p and k not in used_t:
                tracks[k].append((t, people[i]))
                used_p.add(i)
                used_t.add(k)
        tracks += [
            [(t, p)]
            for i, p in enumerate(people)
            if i not in used_p and pose_box(p.keypoints, p.confidence, cfg.min_confidence) is not None
        ]
    return tracks


def track_score(track: list[tuple[int, Person]]) -> float:
    """Largest and most persistent: summed box area (pixels) over the frames it is seen."""
    return float(sum(box_height(pose_box(*p)) ** 2 for _, p in track))


def choose_dancer(detections: list[list[Person]], cfg: TrackConfig) -> tuple[int, Person, int]:
    """(frame index, pose) where the chosen dancer's track starts, and the number of tracks."""
    tracks = link_tracks(detections, cfg)
    if not tracks:
        raise ValueError("no person in the frames given")
    best = max(tracks, key=track_score)
    return best[0][0], best[0][1], len(tracks)


class DancerTracker:
    """``step(frame, index)`` -> the dancer's ``Person`` in this frame, or None."""

    def __init__(self, backend: PoseBackend, seed: Person, seed_frame: np.ndarray, cfg: TrackConfig):
        self.backend, self.cfg = backend, cfg
        self.last, self.missing = seed, 0
        self.appearance = torso_histogram(seed_frame, seed)
        self.others: list[Person] = []  # people recently mistaken for the dancer, painted out
        self.others_age = 0
        self.stats = {
            "painted_out_retries": 0,
            "rejected": 0,
            "whole_frame_searches": 0,
            "reacquired": 0,
            "second_chance": 0,
            "sides_unswapped": 0,
        }

    def _accept(self, frame: np.ndarray, people: list[Person], whole_frame: bool) -> Person | None:
        allowed = min(self.cfg.max_jump * (1 + self.missing), 1.5)
        best, best_score = None, np.inf
        for p in people:
            if pose_box(p.keypoints, p.confidence, self.cfg.min_confidence) is None:
                continue
            app = appearance_distance(torso_histogram(frame, p), self.appearance)
            move = pose_distance(p, self.last, self.cfg.min_confidence)
            if app > self.cfg.max_appearance or (not whole_frame and move > allowed):
                self.stats["rejected"] += 1
                continue
            score = app + (0.0 if whole_frame else move)
            if score < best_score:
                best, best_score = p, score
        return best

    def _second_chance(self, frame: np.ndarray, index: int, box) -> Person | None:
        """Mirrored, still-image, wider and tighter crops (``PoseBackend.second_chance``), each
        held to the same motion and colour checks: the frames a dancer is lost in are the
        spins and fast turns that make a dance."""
        for people in self.backend.second_chance(frame, index, box, self._avoid()):
            found = self._accept(frame, people, whole_frame=False)
            if found is not None:
                self.stats["second_chance"] += 1
                return found
        return None

    def _unswap(self, p: Person) -> Person:
        """The detector's left and right flip in back views; between two frames a real swap is
        far rarer, so a pose that continues the last one much better with its sides exchanged
        has them exchanged."""
        from generator.contract.skeleton import MIRROR

        mirrored = Person(p.keypoints[list(MIRROR)], p.confidence[list(MIRROR)], p.mask, p.mask_box)
        d, d_swap = (pose_distance(q, self.last, self.cfg.min_confidence) for q in (p, mirrored))
        if d > 0.05 and d_swap < 0.5 * d:
            self.stats["sides_unswapped"] += 1
            return mirrored
        return p

    def _avoid(self) -> Avoid | None:
        """The people recently mistaken for the dancer (grown as they age, since they move)."""
        if not self.others or self.others_age > self.cfg.avoid_frames:
            return None
        return Avoid(self.others, keep=self.last, dilate=0.02 * (1 + self.others_age / 4))

    def step(self, frame: np.ndarray, index: int) -> Person | None:
        cfg, found = self.cfg, None
        if self.missing <= cfg.lost_after:
            box = pose_box(self.last.keypoints, self.last.confidence, cfg.min_confidence)
            search = square_around(box, cfg.search_scale * (1 + 0.1 * min(self.missing, 5)))
            people = self.backend.detect_in(frame, index, search, self._avoid())
            found = self._accept(frame, people, whole_frame=False)
            if found is None and people and self.backend.single_person:
                # it locked on to someone else: paint them out (for a while) and look again
                self.backend.reset_tracking()
                self.stats["painted_out_retries"] += 1
                self.others, self.others_age = people, 0
                people = self.backend.detect_in(frame, index, search, self._avoid())
                found = self._accept(frame, people, whole_frame=False)
            if found is None:
                found = self._second_chance(frame, index, search)
            self.others_age += 1
        else:
            self.stats["whole_frame_searches"] += 1
            self.backend.reset_tracking()
            found = self._accept(frame, self.backend.detect(frame, index), whole_frame=True)
            if found is None:  # the whole frame failed too: harder looks around where they were
                box = pose_box(self.last.keypoints, self.last.confidence, cfg.min_confidence)
                found = self._second_chance(frame, index, square_around(box, 2 * cfg.search_scale))
            if found is not None:
                self.stats["reacquired"] += 1
        if found is None:
            self.missing += 1
            return None
        found = self._unswap(found)
        hist = torso_histogram(frame, found)
        if hist is not None and self.appearance is not None and self.missing == 0:
            self.appearance = (0.9 * self.appearance + 0.1 * hist).astype(np.float32)
        elif self.appearance is None:
            self.appearance = hist
        self.last, self.missing = found, 0
        return found


# --- per-frame labels ------------------------------------------------------------------

OK, FILLED, POOR, GAP, NONE = "ok", "filled", "poor_pose", "long_gap", "no_person"


def core_count(cf: np.ndarray, min_conf: float) -> np.ndarray:
    return (cf[..., CORE_JOINTS] >= min_conf).sum(-1)


def gap_runs(found: np.ndarray) -> list[tuple[int, int, bool]]:
    """Runs [a, b) of frames without a detection, and whether each has detections on both sides."""
    runs, t, n = [], 0, len(found)
    while t < n:
        if found[t]:
            t += 1
            continue
        a = t
        while t < n and not found[t]:
            t += 1
        runs.append((a, t, a > 0 and t < n))
    return runs


def label_frames(found: np.ndarray, cf: np.ndarray, max_gap: int, min_conf: float, min_core: int) -> np.ndarray:
    """One label a frame; ``cf`` is the confidence after gap filling."""
    labels = np.where(found, OK, NONE).astype(object)
    seen = np.flatnonzero(found)
    for a, b, inside in gap_runs(found):
        if inside and b - a <= max_gap:
            labels[a:b] = FILLED
        elif len(seen) and seen[0] < a and b <= seen[-1]:
            labels[a:b] = GAP
    kept = (labels == OK) | (labels == FILLED)
    labels[kept & (core_count(cf, min_conf) < min_core)] = POOR
    return labels


def interpolate_gaps(kp: np.ndarray, cf: np.ndarray, max_gap: int, min_conf: float) -> tuple[np.ndarray, np.ndarray]:
    """Each joint interpolated linearly over its missing runs of at most ``max_gap`` frames that
    have the joint on both sides. A filled joint's confidence falls from its ends' towards the
    middle of the gap (to half the lower one), and never below ``min_conf``, so it is drawn and
    counted: a spin's hidden wrist is still a wrist, near where it was."""
    kp, cf = kp.copy(), cf.copy()
    for j in range(kp.shape[1]):
        present = np.flatnonzero(cf[:, j] >= min_conf)
        for a, b in zip(present[:-1], present[1:]):
            gap = b - a - 1
            if 0 < gap <= max_gap:
                i = np.arange(1, gap + 1)
                w = (i / (gap + 1))[:, None]
                kp[a + 1 : b, j] = kp[a, j] * (1 - w) + kp[b, j] * w
                middle = 2 * np.minimum(i, gap + 1 - i) / (gap + 1)
                cf[a + 1 : b, j] = np.maximum(min_conf, min(cf[a, j], cf[b, j]) * (1 - 0.5 * middle))
    return kp, cf


def segments(kept: np.ndarray) -> list[tuple[int, int]]:
    """Runs [a, b) of consecutive kept frames."""
    return [(a, b) for a, b, _ in gap_runs(~kept)]


# --- smoothing ---------------------------------------------------------------------------


def one_euro(
    x: np.ndarray, valid: np.ndarray, fps: float, min_cutoff: float = 1.0, beta: float = 6.0, d_cutoff: float = 4.0
) -> np.ndarray:
    """One Euro filter (Casiez et al. 2012) along axis 0 of x (T, N, 2), per point.

    The cutoff rises with speed: still joints are smoothed hard, fast ones follow with
    little lag. Units of ``beta`` are those of x per second. Invalid samples are held.
    """

    def alpha(cutoff):
        tau = 1.0 / (2 * np.pi * cutoff)
        return 1.0 / (1.0 + tau * fps)

    out = x.astype(np.float64).copy()
    prev = x[0].astype(np.float64)
    dprev = np.zeros_like(prev)
    started = valid[0].copy()
    a_d = alpha(d_cutoff)
    for t in range(1, len(x)):
        cur = x[t].astype(np.float64)
        v = valid[t][:, None]
        dx = (cur - prev) * fps
        dhat = a_d * dx + (1 - a_d) * dprev
        speed = np.linalg.norm(dhat, axis=-1, keepdims=True)
        a = alpha(min_cutoff + beta * speed)
        new = a * cur + (1 - a) * prev
        fresh = v & ~started[:, None]  # first sample of a joint: take it as is
        new = np.where(fresh, cur, new)
        prev = np.where(v, new, prev)
        dprev = np.where(v & ~fresh, dhat, dprev)
        started |= valid[t]
        out[t] = np.where(v, new, x[t])
    return out.astype(np.float32)


def smooth_track(
    kp: np.ndarray,
    cf: np.ndarray,
    kept: np.ndarray,
    fps: float,
    height: float,
    min_cutoff: float,
    beta: float,
    d_cutoff: float,
) -> np.ndarray:
    """One Euro over each run of kept frames, in body-height units."""
    out = kp.copy()
    for a, b in segments(kept):
        x = kp[a:b] / height
        out[a:b] = one_euro(x, cf[a:b] > 0, fps, min_cutoff, beta, d_cutoff) * height
    return np.where((cf > 0)[..., None], out, 0).astype(np.float32)


__all__ = [
    "DancerTracker",
    "TrackConfig",
    "choose_dancer",
    "interpolate_gaps",
    "label_frames",
    "link_tracks",
    "one_euro",
    "segments",
    "smooth_track",
]


# --- following the dancer through a whole video -----------------------------------------


def track_video(
    video, backend: PoseBackend, tc: TrackConfig, max_frames: int | None = None, progress: bool = True, counted=None
):
    """Follow one dancer through a video: (kp (T,21,2), cf (T,21), found (T,), people
    [Person|None], (w, h), stats). ``counted(frames)``: wraps the frame iterator to report
    progress (the caller's own progress lines); default a tqdm bar on a terminal."""
    people: list[Person | None] = []
    size, tracker, pending, stats = None, None, [], {}
    seed_at = None
    if isinstance(backend, OpenPoseJsonBackend):  # all poses known up front: pick over the whole video
        dets = [backend.detect(None, t) for t in range(len(backend))]
        if not any(dets):
            raise InputError(backend.folder, "no person in any OpenPose frame")
        seed_at, seed, stats["people_tracks"] = choose_dancer(dets, tc)
    frames = read_video(video, max_frames)
    bar = (
        counted(frames)
        if counted is not None
        else tqdm(frames, desc="finding the dancer", unit="frame", disable=None if progress else True)
    )
    for t, frame in enumerate(bar):
        size = (frame.shape[1], frame.shape[0])
        if tracker is None and seed_at is not None:
            if t < seed_at:
                people.append(None)
                continue
            tracker = DancerTracker(backend, seed, frame, tc)
        if tracker is None:  # looking at the first frames with people to choose the dancer
            found = backend.detect(frame, t)
            if found or pending:
                pending.append((t, frame, found))
            else:
                people.append(None)
            if sum(bool(f) for _, _, f in pending) >= tc.seed_frames or len(pending) >= 4 * tc.seed_frames:
                tracker = _start_from_pending(pending, backend, tc, people, stats)
                pending = []
            continue
        people.append(tracker.step(frame, t))
    if tracker is None and pending and any(f for _, _, f in pending):
        tracker = _start_from_pending(pending, backend, tc, people, stats)
    if size is None:
        raise InputError(video, "video has no frames")
    if len(people) < 2:
        raise InputError(video, "holds a single frame (an image?); prepare needs a video")
    if tracker is None or not any(p is not None for p in people):
        raise InputError(video, f"no person found in any of its {len(people)} frames")
    stats.update(tracker.stats)
    kp = np.zeros((len(people), 21, 2), np.float32)
    cf = np.zeros((len(people), 21), np.float32)
    for t, p in enumerate(people):
        if p is not None:
            kp[t], cf[t] = p
    return kp, cf, np.array([p is not None for p in people]), people, size, stats


def _start_from_pending(pending, backend, tc, people, stats) -> DancerTracker:
    t0 = pending[0][0]
    at, seed, stats["people_tracks"] = choose_dancer([f for _, _, f in pending], tc)
    backend.reset_tracking()
    tracker = DancerTracker(backend, seed, pending[at][1], tc)
    for t, frame, _ in pending:
        people.append(tracker.step(frame, t) if t >= t0 + at else None)
    return tracker
