"""How a drawn dancer looks: clothes, skin, hair, build and the room they dance in.

``APPEARANCES`` holds the named dancers. Each one also carries body proportions (ratios
applied to ``body.Body``), so that a dancer folder made for one appearance has its own
bone lengths and "a new dancer" differs in shape as well as in colour.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from train.data.synthetic.body import FLOOR_FRACTION, Body

RGB = tuple[int, int, int]


@dataclass(frozen=True)
class Appearance:
    name: str
    skin: RGB
    hair: RGB
    hair_style: str  # short | long | bun | curly | ponytail
    shirt: RGB
    pattern: str  # plain | stripes | dots | check
    pattern_colour: RGB
    sleeves: str  # short | long
    trousers: RGB
    legwear: str  # long | shorts
    shoes: RGB
    build: float = 1.0  # limb thickness
    proportions: tuple[tuple[str, float], ...] = ()  # Body field -> ratio
    wall: RGB = (200, 200, 205)
    wall_low: RGB = (170, 170, 180)
    floor: RGB = (140, 110, 85)
    floor_line: RGB = (115, 88, 66)

    def body(self, base: Body | None = None) -> Body:
        return (base or Body()).scaled(**dict(self.proportions))


APPEARANCES = {
    "ava": Appearance(
        "ava",
        skin=(236, 192, 160),
        hair=(60, 38, 25),
        hair_style="long",
        shirt=(200, 40, 50),
        pattern="stripes",
        pattern_colour=(245, 235, 225),
        sleeves="short",
        trousers=(50, 75, 130),
        legwear="long",
        shoes=(235, 235, 235),
        build=0.9,
        proportions=(("thigh", 1.03), ("shin", 1.03), ("shoulder", 0.92), ("hip", 1.05)),
        wall=(214, 206, 188),
        wall_low=(186, 176, 160),
        floor=(150, 112, 80),
        floor_line=(120, 86, 60),
    ),
    "ben": Appearance(
        "ben",
        skin=(150, 100, 70),
        hair=(20, 18, 18),
        hair_style="curly",
        shirt=(40, 140, 80),
        pattern="plain",
        pattern_colour=(40, 140, 80),
        sleeves="short",
        trousers=(35, 35, 40),
        legwear="long",
        shoes=(200, 60, 40),
        build=1.15,
        proportions=(("shoulder", 1.10), ("upper_arm", 1.03), ("torso", 1.04), ("thigh", 0.97)),
        wall=(175, 195, 210),
        wall_low=(150, 168, 185),
        floor=(120, 120, 125),
        floor_line=(96, 96, 102),
    ),
    "chloe": Appearance(
        "chloe",
        skin=(250, 215, 190),
        hair=(215, 170, 80),
        hair_style="ponytail",
        shirt=(250, 205, 60),
        pattern="dots",
        pattern_colour=(40, 60, 160),
        sleeves="short",
        trousers=(230, 120, 150),
        legwear="shorts",
        shoes=(70, 70, 200),
        build=0.95,
        proportions=(("thigh", 0.95), ("shin", 0.95), ("torso", 1.02), ("neck", 0.95)),
        wall=(200, 215, 190),
        wall_low=(172, 188, 165),
        floor=(170, 140, 105),
        floor_line=(140, 112, 82),
    ),
    "dev": Appearance(
        "dev",
        skin=(200, 150, 110),
        hair=(35, 30, 30),
        hair_style="short",
        shirt=(40, 50, 110),
        pattern="check",
        pattern_colour=(200, 200, 215),
        sleeves="long",
        trousers=(150, 150, 145),
        legwear="long",
        shoes=(30, 30, 30),
        build=1.05,
        proportions=(("thigh", 1.06), ("shin", 1.05), ("upper_arm", 1.04), ("forearm", 1.04)),
        wall=(225, 200, 200),
        wall_low=(195, 170, 172),
        floor=(95, 80, 70),
        floor_line=(75, 62, 54),
    ),
    "emi": Appearance(
        "emi",
        skin=(240, 200, 175),
        hair=(25, 20, 35),
        hair_style="bun",
        shirt=(150, 90, 190),
        pattern="plain",
        pattern_colour=(150, 90, 190),
        sleeves="long",
        trousers=(240, 240, 235),
        legwear="long",
        shoes=(150, 90, 190),
        build=0.85,
        proportions=(("shoulder", 0.9), ("hip", 0.95), ("forearm", 0.97), ("shin", 1.02)),
        wall=(190, 190, 215),
        wall_low=(160, 160, 190),
        floor=(185, 175, 160),
        floor_line=(155, 146, 132),
    ),
}
DEFAULT_APPEARANCE = "ava"


def get_appearance(appearance: "Appearance | str") -> Appearance:
    if isinstance(appearance, Appearance):
        return appearance
    try:
        return APPEARANCES[appearance]
    except KeyError:
        raise ValueError(f"unknown appearance {appearance!r}; known: {', '.join(APPEARANCES)}") from None


@lru_cache(maxsize=32)
def background(appearance: Appearance, size: tuple[int, int] = (256, 256)) -> np.ndarray:
    """The empty room, (H, W, 3) uint8 RGB: a lit wall, a skirting board and a wooden floor
    in perspective. Read-only (cached): copy before drawing on it."""
    w, h = size
    horizon = int(round((FLOOR_FRACTION - 0.17) * h))
    img = np.zeros((h, w, 3), np.float32)
    t = np.linspace(0, 1, max(horizon, 1))[:, None, None]
    wall = np.array(appearance.wall, np.float32) * (1 - t) + np.array(appearance.wall_low, np.float32) * t
    # A soft spotlight on the wall behind the dancer.
    xs = (np.arange(w) - w / 2) / w
    ys = (np.arange(max(horizon, 1)) - 0.45 * h) / h
    spot = np.exp(-(xs[None, :] ** 2 + ys[:, None] ** 2) / 0.08)[..., None]
    img[:horizon] = np.clip(wall * (0.88 + 0.2 * spot), 0, 255)
    floor = np.array(appearance.floor, np.float32)
    depth = np.linspace(0, 1, h - horizon)[:, None, None]
    img[horizon:] = floor * (0.8 + 0.25 * depth)
    out = img.astype(np.uint8)
    # Planks converging to a vanishing point above the room, and a skirting board.
    vx, vy = w / 2, horizon - 1.2 * h
    for k in range(-12, 13):
        x_bottom = w / 2 + k * w / 7
        x_top = vx + (x_bottom - vx) * (horizon - vy) / (h - vy)
        cv2.line(
            out,
            (int(round(x_top * 16)), horizon * 16),
            (int(round(x_bottom * 16)), h * 16),
            appearance.floor_line,
            1,
            cv2.LINE_AA,
            4,
        )
    for frac in (0.25, 0.55):
        y = int(round(horizon + frac * (h - horizon)))
        cv2.line(out, (0, y), (w, y), appearance.floor_line, 1, cv2.LINE_AA)
    board = max(2, h // 40)
    dark = tuple(int(c * 0.7) for c in appearance.wall_low)
    cv2.rectangle(out, (0, horizon - board), (w, horizon), dark, -1)
    out.setflags(write=False)
    return out
