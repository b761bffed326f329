"""The drawn dancer: one 21-joint pose -> an RGB picture of a clothed person in a room.

Body parts are anti-aliased OpenCV shapes on a premultiplied RGBA layer (so the layer's
alpha is the person mask), each shaded in three tones with light from the upper left;
shirt patterns follow the torso. The layer is composited over the appearance's room with
a soft contact shadow under the feet. Same pose + appearance + size -> same image.
"""

from __future__ import annotations

import cv2
import numpy as np

from generator.contract.skeleton import J
from train.data.synthetic.appearance import APPEARANCES, DEFAULT_APPEARANCE, Appearance, background, get_appearance
from train.data.synthetic.body import FLOOR_FRACTION, HEIGHT_FRACTION, Body

__all__ = ["draw_dancer", "APPEARANCES", "DEFAULT_APPEARANCE", "Appearance"]

SHIFT = 4  # OpenCV fixed point: 1/16 pixel
ONE = 1 << SHIFT
LIGHT = np.array([-0.6, -0.8])  # light comes from the upper left
TORSO = Body().torso  # body height = torso length / TORSO


def _p(xy) -> tuple[int, int]:
    return int(round(float(xy[0]) * ONE)), int(round(float(xy[1]) * ONE))


def _tone(colour, k: float) -> tuple[int, int, int, int]:
    return tuple(int(min(255, max(0, c * k + (k - 1) * 40 * (k > 1)))) for c in colour[:3]) + (255,)


class _Painter:
    """Draws shaded shapes on an RGBA layer; optionally records them in a part mask."""

    def __init__(self, size: tuple[int, int]):
        w, h = size
        self.layer = np.zeros((h, w, 4), np.uint8)
        self.part = None

    def begin_part(self):
        self.part = np.zeros(self.layer.shape[:2], np.uint8)

    def end_part(self) -> np.ndarray:
        part, self.part = self.part, None
        return part

    def line(self, a, b, width: float, colour):
        width = max(1, int(round(width)))
        cv2.line(self.layer, _p(a), _p(b), colour, width, cv2.LINE_AA, SHIFT)
        if self.part is not None:
            cv2.line(self.part, _p(a), _p(b), 255, width, cv2.LINE_AA, SHIFT)

    def capsule(self, a, b, width: float, colour):
        """A limb: dark rim, base tone, and a highlight stripe on the lit side."""
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        d = b - a
        n = np.array([-d[1], d[0]]) / (np.linalg.norm(d) + 1e-6)
        if n @ LIGHT < 0:
            n = -n
        self.line(a, b, width, _tone(colour, 0.62))
        self.line(a - n * width * 0.06, b - n * width * 0.06, width * 0.78, _tone(colour, 1.0))
        off = n * width * 0.2
        self.line(a + off, b + off, width * 0.3, _tone(colour, 1.22))

    def polygon(self, pts, colour, shade: bool = True):
        pts = np.asarray(pts, np.float64)
        cv2.fillPoly(
            self.layer,
            [np.round(pts * ONE).astype(np.int32)],
            _tone(colour, 0.62 if shade else 1.0),
            cv2.LINE_AA,
            SHIFT,
        )
        if self.part is not None:
            cv2.fillPoly(self.part, [np.round(pts * ONE).astype(np.int32)], 255, cv2.LINE_AA, SHIFT)
        if shade:
            c = pts.mean(0)
            inner = c + (pts - c) * 0.86 - LIGHT * 0.02 * np.ptp(pts, 0).max()
            cv2.fillPoly(self.layer, [np.round(inner * ONE).astype(np.int32)], _tone(colour, 1.0), cv2.LINE_AA, SHIFT)
            lit = c + (pts - c) * 0.5 + LIGHT * 0.12 * np.ptp(pts, 0).max()
            cv2.fillPoly(self.layer, [np.round(lit * ONE).astype(np.int32)], _tone(colour, 1.1), cv2.LINE_AA, SHIFT)

    def ellipse(self, centre, axes, angle: float, colour, start=0, end=360, rim: bool = True):
        axes_i = (max(1, int(round(axes[0] * ONE))), max(1, int(round(axes[1] * ONE))))
        if rim:
            big = (axes_i[0] + ONE, axes_i[1] + ONE)
            cv2.ellipse(self.layer, _p(centre), big, angle, start, end, _tone(colour, 0.62), -1, cv2.LINE_AA, SHIFT)
        cv2.ellipse(self.layer, _p(centre), axes_i, angle, start, end, _tone(colour, 1.0), -1, cv2.LINE_AA, SHIFT)
        if self.part is not None:
            cv2.ellipse(self.part, _p(centre), axes_i, angle, start, end, 255, -1, cv2.LINE_AA, SHIFT)

    def apply_pattern(self, part: np.ndarray, field: np.ndarray, base, colour):
        """Recolour the pattern's 'on' pixels inside ``part``, keeping the shading."""
        on = (part.astype(np.float32) / 255.0) * field
        ratio = (np.array(colour, np.float32) + 20) / (np.array(base, np.float32) + 20)
        rgb = self.layer[..., :3].astype(np.float32)
        rgb *= 1 + on[..., None] * (ratio - 1)
        self.layer[..., :3] = np.minimum(rgb, self.layer[..., 3:4]).astype(np.uint8)


def _pattern_field(kind: str, size, origin, up, unit: float) -> np.ndarray | None:
    """A 0..1 pattern in torso coordinates (moves and tilts with the body)."""
    if kind == "plain":
        return None
    w, h = size
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    dx, dy = xs - origin[0], ys - origin[1]
    side = np.array([-up[1], up[0]])
    u = (dx * side[0] + dy * side[1]) / unit
    v = (dx * up[0] + dy * up[1]) / unit
    if kind == "stripes":
        return np.clip((np.sin(v * 2 * np.pi / 0.05) - 0.1) * 3, 0, 1)
    if kind == "check":
        return (0.5 * (np.sin(u * 2 * np.pi / 0.07) * np.sin(v * 2 * np.pi / 0.07) > 0)).astype(np.float32)
    if kind == "dots":
        fu, fv = (u / 0.045) % 1 - 0.5, (v / 0.045 + 0.5 * (np.floor(u / 0.045) % 2)) % 1 - 0.5
        return np.clip((0.28 - np.sqrt(fu**2 + fv**2)) * 12, 0, 1)
    raise ValueError(f"unknown shirt pattern {kind!r}")


def _unit(v) -> np.ndarray:
    v = np.asarray(v, np.float64)
    return v / (np.linalg.norm(v) + 1e-9)


def _height_px(kp, ok, size) -> float:
    if ok[J["neck"]] and ok[J["mid_hip"]]:
        torso = np.linalg.norm(kp[J["neck"]] - kp[J["mid_hip"]])
        if torso > 1:
            return float(torso / TORSO)
    return HEIGHT_FRACTION * size[1]


def _draw_head(pt: _Painter, a: Appearance, kp, ok, s: float, back: bool):
    nose, neck = kp[J["nose"]], kp[J["neck"]]
    if ok[J["r_ear"]] and ok[J["l_ear"]]:
        ears = (kp[J["r_ear"]] + kp[J["l_ear"]]) / 2
        across = kp[J["l_ear"]] - kp[J["r_ear"]]
        up = _unit(np.array([across[1], -across[0]])) if np.linalg.norm(across) > 1e-3 else _unit(nose - neck)
    else:
        ears, up = nose, _unit(nose - neck)
    centre = ears + up * 0.025 * s
    angle = float(np.degrees(np.arctan2(up[0], -up[1])))
    ax = (0.064 * s, 0.078 * s)
    side = np.array([-up[1], up[0]])
    if back:
        if a.hair_style == "long":
            top, low = centre - up * 0.02 * s, centre - up * 0.16 * s
            pt.line(top, low, 0.13 * s, _tone(a.hair, 0.8))
        if a.hair_style == "ponytail":
            tail0 = centre + side * 0.05 * s + up * 0.02 * s
            pt.capsule(tail0, tail0 + side * 0.05 * s - up * 0.12 * s, 0.045 * s, a.hair)
        return
    pt.ellipse(centre, ax, angle, a.skin)
    # Face: follows the nose, so it slides sideways when the head turns.
    face = nose + up * 0.005 * s
    for k in (-1, 1):
        eye = face + up * 0.03 * s + side * k * 0.024 * s
        cv2.circle(pt.layer, _p(eye), max(1, int(0.008 * s * ONE)), (30, 25, 25, 255), -1, cv2.LINE_AA, SHIFT)
        brow = eye + up * 0.016 * s
        pt.line(brow - side * 0.01 * s, brow + side * 0.01 * s, max(1, 0.005 * s), _tone(a.hair, 0.9))
    mouth = face - up * 0.028 * s
    axes_m = (max(1, int(0.014 * s * ONE)), max(1, int(0.006 * s * ONE)))
    cv2.ellipse(
        pt.layer, _p(mouth), axes_m, angle, 0, 180, (150, 50, 55, 255), max(1, int(0.006 * s)), cv2.LINE_AA, SHIFT
    )
    cv2.circle(pt.layer, _p(face), max(1, int(0.007 * s * ONE)), _tone(a.skin, 0.8), -1, cv2.LINE_AA, SHIFT)
    # Hair: a cap over the top half of the head, plus the style's extra.
    cap = (ax[0] * 1.1, ax[1] * 1.08)
    pt.ellipse(centre + up * 0.008 * s, cap, angle, a.hair, 180, 360)
    fringe = centre + up * 0.035 * s
    pt.line(fringe - side * 0.045 * s, fringe + side * 0.045 * s, 0.02 * s, _tone(a.hair, 1.0))
    if a.hair_style == "bun":
        pt.ellipse(centre + up * 0.085 * s, (0.032 * s, 0.028 * s), angle, a.hair)
    elif a.hair_style == "curly":
        for k in range(-3, 4):
            c = centre + up * (0.055 - 0.004 * abs(k)) * s + side * k * 0.019 * s - up * 0.005 * s * (abs(k) == 3)
            pt.ellipse(c, (0.024 * s, 0.024 * s), 0, a.hair)
    elif a.hair_style == "long":
        for k in (-1, 1):
            lock = centre + side * k * 0.055 * s
            pt.capsule(lock, lock - up * 0.09 * s + side * k * 0.008 * s, 0.03 * s, a.hair)


def _limb_ok(ok, *names) -> bool:
    return all(ok[J[n]] for n in names)


def draw_dancer(
    keypoints: np.ndarray,
    confidence: np.ndarray | None = None,
    appearance: Appearance | str = DEFAULT_APPEARANCE,
    size: tuple[int, int] = (256, 256),
    return_mask: bool = False,
    floor_y: float | None = None,
):
    """Draw one pose (21, 2) pixel keypoints as a person; returns (H, W, 3) uint8 RGB, and
    with ``return_mask`` also the (H, W) uint8 person mask (0..255, anti-aliased).

    Parts touching a joint with confidence 0 are left out. ``floor_y`` (pixels) is where
    the contact shadow lies; by default the synthetic world's floor line."""
    a = get_appearance(appearance)
    size = (int(size[0]), int(size[1]))
    kp = np.asarray(keypoints, np.float64).reshape(-1, 2)
    cf = np.ones(len(kp)) if confidence is None else np.asarray(confidence, np.float64).reshape(-1)
    ok = (cf > 0) & np.isfinite(kp).all(1)
    s = _height_px(kp, ok, size)
    floor_y = FLOOR_FRACTION * size[1] if floor_y is None else float(floor_y)
    pt = _Painter(size)
    b = a.build * 1.15
    k = lambda n: kp[J[n]]

    if _limb_ok(ok, "nose", "neck"):
        _draw_head(pt, a, kp, ok, s, back=True)
        pt.capsule(k("neck"), k("neck") + (k("nose") - k("neck")) * 0.55, 0.055 * s * b, a.skin)
    # Legs and shoes.
    for side in ("r", "l"):
        hip, knee, ankle, toe = (f"{side}_hip", f"{side}_knee", f"{side}_ankle", f"{side}_big_toe")
        if _limb_ok(ok, hip, knee):
            pt.capsule(k(hip), k(knee), 0.09 * s * b, a.trousers)
        if _limb_ok(ok, knee, ankle):
            shin_colour = a.skin if a.legwear == "shorts" else a.trousers
            if a.legwear == "shorts":
                pt.capsule(k(hip) * 0.1 + k(knee) * 0.9, k(knee), 0.088 * s * b, a.trousers)
            pt.capsule(k(knee), k(ankle), (0.06 if a.legwear == "shorts" else 0.072) * s * b, shin_colour)
        if _limb_ok(ok, ankle, toe):
            tip = k(toe) + (k(toe) - k(ankle)) * 0.35
            pt.capsule(k(ankle), tip, 0.055 * s, a.shoes)
            pt.line(k(ankle) + (0, 0.02 * s), tip + (0, 0.012 * s), 0.02 * s, _tone(a.shoes, 0.5))
    if _limb_ok(ok, "r_hip", "l_hip", "mid_hip"):
        down = _unit(k("mid_hip") - k("neck")) if ok[J["neck"]] else np.array([0.0, 1.0])
        across = k("l_hip") - k("r_hip")
        spread = _unit(across) * 0.03 * s * b
        pelvis = [
            k("r_hip") - spread - down * 0.03 * s,
            k("l_hip") + spread - down * 0.03 * s,
            k("l_hip") + spread * 0.6 + down * 0.045 * s,
            k("r_hip") - spread * 0.6 + down * 0.045 * s,
        ]
        pt.polygon(pelvis, a.trousers)
    # Torso (shirt) with its pattern.
    if _limb_ok(ok, "neck", "mid_hip", "r_shoulder", "l_shoulder"):
        up = _unit(k("neck") - k("mid_hip"))
        across = _unit(k("l_shoulder") - k("r_shoulder"))
        waist = 0.085 * s * b * max(0.55, abs(np.linalg.norm(k("l_shoulder") - k("r_shoulder"))) / (0.23 * s))
        shirt = [
            k("r_shoulder") - across * 0.02 * s * b + up * 0.01 * s,
            k("l_shoulder") + across * 0.02 * s * b + up * 0.01 * s,
            k("mid_hip") + across * waist + up * 0.02 * s,
            k("mid_hip") - across * waist + up * 0.02 * s,
        ]
        pt.begin_part()
        pt.polygon(shirt, a.shirt)
        pt.line(k("r_shoulder"), k("l_shoulder"), 0.06 * s * b, _tone(a.shirt, 1.0))
        torso_part = pt.end_part()
        field = _pattern_field(a.pattern, size, k("neck"), -up, s)
        if field is not None:
            pt.apply_pattern(torso_part, field, a.shirt, a.pattern_colour)
        collar = k("neck") + up * 0.005 * s
        pt.ellipse(
            collar,
            (0.03 * s, 0.014 * s),
            float(np.degrees(np.arctan2(across[1], across[0]))),
            _tone(a.skin, 0.85),
            0,
            180,
            rim=False,
        )
    if _limb_ok(ok, "nose", "neck"):
        _draw_head(pt, a, kp, ok, s, back=False)
    # Arms: sleeves (patterned like the shirt), skin, hands.
    for side in ("r", "l"):
        sh, el, wr, hd = (f"{side}_shoulder", f"{side}_elbow", f"{side}_wrist", f"{side}_hand")
        pt.begin_part()
        if _limb_ok(ok, sh, el):
            if a.sleeves == "short":
                pt.capsule(k(sh), k(el), 0.056 * s * b, a.skin)
                pt.capsule(k(sh), k(sh) + (k(el) - k(sh)) * 0.5, 0.068 * s * b, a.shirt)
            else:
                pt.capsule(k(sh), k(el), 0.062 * s * b, a.shirt)
        if _limb_ok(ok, el, wr):
            long_sleeve = a.sleeves == "long"
            pt.capsule(k(el), k(wr), (0.054 if long_sleeve else 0.046) * s * b, a.shirt if long_sleeve else a.skin)
        sleeve = pt.end_part()
        if a.pattern != "plain" and ok[J["neck"]] and ok[J["mid_hip"]] and ok[J[sh]]:
            up = _unit(k("neck") - k("mid_hip"))
            field = _pattern_field(a.pattern, size, k("neck"), -up, s)
            sl = sleeve.copy()
            if a.sleeves == "short" and ok[J[el]]:  # only the sleeve, not the bare arm
                sl = np.zeros_like(sleeve)
                cv2.line(
                    sl,
                    _p(k(sh)),
                    _p(k(sh) + (k(el) - k(sh)) * 0.5),
                    255,
                    max(1, int(0.068 * s * b)),
                    cv2.LINE_AA,
                    SHIFT,
                )
            pt.apply_pattern(sl, field, a.shirt, a.pattern_colour)
        if _limb_ok(ok, wr, hd):
            d = k(hd) - k(wr)
            palm = k(wr) + d * 0.45
            ang = float(np.degrees(np.arctan2(d[1], d[0])))
            pt.ellipse(palm, (0.034 * s, 0.023 * s), ang, a.skin)
            thumb_dir = _unit(np.array([-d[1], d[0]])) * (1 if side == "l" else -1)
            pt.line(
                palm + thumb_dir * 0.012 * s, palm + thumb_dir * 0.026 * s + d * 0.3, 0.012 * s, _tone(a.skin, 0.95)
            )
        elif ok[J[wr]]:
            pt.ellipse(k(wr), (0.026 * s, 0.026 * s), 0, a.skin)

    # Composite the premultiplied layer over the room with a contact shadow.
    room = background(a, size).astype(np.float32)
    _shadow(room, kp, ok, s, floor_y)
    layer = pt.layer.astype(np.float32)
    alpha = layer[..., 3:4] / 255.0
    out = room * (1 - alpha) + layer[..., :3]
    image = np.clip(out + 0.5, 0, 255).astype(np.uint8)
    return (image, pt.layer[..., 3].copy()) if return_mask else image


def _shadow(room: np.ndarray, kp, ok, s: float, floor_y: float) -> None:
    """Darken the floor under each foot, fainter and wider the higher the foot is."""
    h, w = room.shape[:2]
    top, bottom = int(max(0, floor_y - 0.08 * s)), int(min(h, floor_y + 0.08 * s + 2))
    if bottom <= top:
        return
    strip = np.zeros((bottom - top, w), np.uint8)
    for side in ("r", "l"):
        pts = [kp[J[n]] for n in (f"{side}_ankle", f"{side}_big_toe") if ok[J[n]]]
        if not pts:
            continue
        foot = np.mean(pts, 0)
        height = max(0.0, floor_y - max(p[1] for p in pts))
        strength = float(np.clip(1 - height / (0.25 * s), 0, 1))
        if strength <= 0:
            continue
        axes = (0.07 * s * (1 + height / (0.3 * s)), 0.016 * s)
        cv2.ellipse(
            strip,
            _p((foot[0], floor_y - top)),
            (int(axes[0] * ONE), int(axes[1] * ONE)),
            0,
            0,
            360,
            int(200 * strength),
            -1,
            cv2.LINE_AA,
            SHIFT,
        )
    if strip.any():
        k = max(3, int(0.03 * s) | 1)
        strip = cv2.GaussianBlur(strip, (k, k), 0)
        room[top:bottom] *= 1 - 0.55 * (strip.astype(np.float32) / 255.0)[..., None]
