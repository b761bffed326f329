"""Small PNG charts drawn with OpenCV (line plots, scatter plots, image strips), so the
evaluation report needs no plotting library."""

from __future__ import annotations

import os

import cv2
import numpy as np

PALETTE = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
]  # RGB
FONT = cv2.FONT_HERSHEY_SIMPLEX


def _text(img, s, xy, scale=0.45, colour=(0, 0, 0), thick=1):
    cv2.putText(img, s, (int(xy[0]), int(xy[1])), FONT, scale, colour, thick, cv2.LINE_AA)


def _nice_ticks(lo: float, hi: float, n: int = 5) -> np.ndarray:
    if hi <= lo:
        hi = lo + 1.0
    raw = (hi - lo) / n
    mag = 10 ** np.floor(np.log10(raw))
    step = min((m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw), default=10 * mag)
    ticks = np.arange(np.ceil(lo / step) * step, hi + 1e-9, step)
    return np.where(np.abs(ticks) < 1e-6 * step, 0.0, ticks)  # no "3.5e-18" for zero


class Axes:
    """A white canvas with a framed plotting area mapping data to pixels."""

    def __init__(self, xlim, ylim, size=(900, 360), title="", xlabel="", ylabel="", margin=(70, 20, 40, 50)):
        self.w, self.h = size
        self.img = np.full((self.h, self.w, 3), 255, np.uint8)
        self.l, self.r, self.t, self.b = margin
        self.xlim, self.ylim = (float(xlim[0]), float(xlim[1])), (float(ylim[0]), float(ylim[1]))
        if self.xlim[1] <= self.xlim[0]:
            self.xlim = (self.xlim[0], self.xlim[0] + 1)
        if self.ylim[1] <= self.ylim[0]:
            self.ylim = (self.ylim[0] - 0.5, self.ylim[0] + 0.5)
        cv2.rectangle(self.img, (self.l, self.t), (self.w - self.r, self.h - self.b), (0, 0, 0), 1)
        for v in _nice_ticks(*self.xlim):
            x, _ = self.px(v, self.ylim[0])
            cv2.line(self.img, (x, self.h - self.b), (x, self.h - self.b + 4), (0, 0, 0), 1)
            _text(self.img, f"{v:g}", (x - 10, self.h - self.b + 18), 0.4)
        for v in _nice_ticks(*self.ylim):
            _, y = self.px(self.xlim[0], v)
            cv2.line(self.img, (self.l - 4, y), (self.l, y), (0, 0, 0), 1)
            _text(self.img, f"{v:.3g}", (4, y + 4), 0.4)
        _text(self.img, title, (self.l, self.t - 6), 0.5)
        _text(self.img, xlabel, (self.w // 2 - 4 * len(xlabel), self.h - 8), 0.45)
        _text(self.img, ylabel, (4, self.t - 6 if not title else self.h - self.b + 34), 0.4)
        self.legend_rows = 0

    def px(self, x, y) -> tuple[int, int]:
        fx = (x - self.xlim[0]) / (self.xlim[1] - self.xlim[0])
        fy = (y - self.ylim[0]) / (self.ylim[1] - self.ylim[0])
        return (
            int(round(self.l + fx * (self.w - self.l - self.r))),
            int(round(self.h - self.b - fy * (self.h - self.t - self.b))),
        )

    def line(self, x, y, colour, label=None, thick=2):
        pts = np.array([self.px(a, b) for a, b in zip(x, y)], np.int32)
        cv2.polylines(self.img, [pts], False, colour, thick, cv2.LINE_AA)
        if label:
            self.legend(label, colour)

    def vlines(self, xs, colour, label=None):
        for x in xs:
            px, _ = self.px(x, self.ylim[0])
            cv2.line(self.img, (px, self.t + 1), (px, self.t + 8), colour, 2)
        if label:
            self.legend(label, colour)

    def scatter(self, x, y, colour, label=None, radius=3):
        for a, b in zip(x, y):
            cv2.circle(self.img, self.px(a, b), radius, colour, -1, cv2.LINE_AA)
        if label:
            self.legend(label, colour)

    def legend(self, label, colour):
        y = self.t + 16 + 16 * self.legend_rows
        x = self.w - self.r + 10 if self.r >= 150 else self.w - self.r - 190
        cv2.rectangle(self.img, (x, y - 9), (x + 14, y + 1), colour, -1)
        _text(self.img, label, (x + 20, y), 0.42)
        self.legend_rows += 1


def hstack(images: list[np.ndarray], gap: int = 8) -> np.ndarray:
    h = max(i.shape[0] for i in images)
    parts = []
    for k, im in enumerate(images):
        pad = np.full((h, im.shape[1], 3), 255, np.uint8)
        pad[: im.shape[0]] = im
        parts.append(pad)
        if k < len(images) - 1:
            parts.append(np.full((h, gap, 3), 255, np.uint8))
    return np.concatenate(parts, 1)


def labelled_rows(rows: list[tuple[str, list[np.ndarray]]], label_width: int = 130, gap: int = 4) -> np.ndarray:
    """A grid: one row of equal tiles per (label, tiles)."""
    out = []
    for label, tiles in rows:
        strip = np.concatenate(
            [np.pad(t, ((gap, gap), (gap // 2, gap // 2), (0, 0)), constant_values=255) for t in tiles], 1
        )
        head = np.full((strip.shape[0], label_width, 3), 255, np.uint8)
        _text(head, label, (6, strip.shape[0] // 2 + 5), 0.5)
        out.append(np.concatenate([head, strip], 1))
    return np.concatenate(out, 0)


def save_png(path: str | os.PathLike, rgb: np.ndarray) -> None:
    from generator.contract.files import atomic_path

    with atomic_path(path, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)):
            raise OSError(f"could not write {path}")
