"""Checks every loader makes before it reads a user's file: a regular file (a FIFO or a device
would hang the reader or never end), a bounded size, JSON of bounded nesting, a path named
inside a folder's metadata that stays inside that folder, and an image whose header declares
at most ``MAX_IMAGE_PIXELS`` before a single pixel is decoded. Any failure is the one-line
``InputError`` naming the file and the field."""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

from generator.contract.errors import InputError

MAX_JSON_BYTES = 16 << 20  # a meta.json or an OpenPose frame
MAX_JSON_DEPTH = 64  # arrays/objects inside each other (ours nest 3 deep)
MAX_IMAGE_PIXELS = 4096 * 2304  # 4K in any aspect, with a margin: ~28 MB as RGB
MAX_IMAGE_SIDE = 8192
MAX_IMAGE_BYTES = 256 << 20


def regular_file(path: str | os.PathLike, what: str = "file", max_bytes: int | None = None) -> Path:
    """``path`` if it is a regular file (after symlinks) of at most ``max_bytes``."""
    path = Path(path)
    try:
        st = path.stat()
    except FileNotFoundError:
        raise InputError(path, f"{what} not found") from None
    except OSError as err:
        raise InputError(path, f"{what} cannot be read ({err.strerror or err})") from None
    if stat.S_ISDIR(st.st_mode):
        raise InputError(path, f"is a folder, not a {what}")
    if not stat.S_ISREG(st.st_mode):
        raise InputError(path, f"{what} is not a regular file (a pipe, socket or device is not read)")
    if max_bytes is not None and st.st_size > max_bytes:
        raise InputError(path, f"{what} is larger than {max_bytes >> 20} MB ({st.st_size} bytes)")
    return path


def inside_folder(folder: str | os.PathLike, name, field: str, what: str = "file") -> Path:
    """The regular file that ``name`` (a relative path from a folder's metadata) names inside
    ``folder``: absolute paths, ``..`` and symlinks that lead outside are refused."""
    folder = Path(folder)
    if not isinstance(name, str) or not name or len(name) > 4096 or "\0" in name:
        raise InputError(folder / "meta.json", f"{field} must be a file name inside the folder, got {name!r:.80}")
    if os.path.isabs(name) or name.startswith("~") or ".." in Path(name).parts:
        raise InputError(
            folder / "meta.json",
            f"{field} {name!r:.200} leads outside the folder (paths in a dancer folder are relative to it)",
        )
    path = folder / name
    try:
        real, root = path.resolve(strict=True), folder.resolve(strict=True)
    except (OSError, RuntimeError):
        raise InputError(path, f"{what} not found") from None
    if real != root and root not in real.parents:
        raise InputError(folder / "meta.json", f"{field} {name!r:.200} leads outside the folder (a symlink)")
    return regular_file(real, what)


def _json_depth(text: str | bytes) -> int:
    """The deepest nesting of [ and { outside strings (json.loads would recurse that deep)."""
    if isinstance(text, bytes):
        text = text.decode("utf-8", "replace")
    depth = deepest = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            if depth > deepest:
                deepest = depth
                if deepest > MAX_JSON_DEPTH:
                    return deepest
        elif ch in "]}":
            depth -= 1
    return deepest


def loads_json(text: str | bytes, source, what: str = "JSON"):
    """``json.loads`` with the nesting bounded first (no RecursionError) and a one-line error."""
    if _json_depth(text) > MAX_JSON_DEPTH:
        raise InputError(source, f"{what} nests deeper than {MAX_JSON_DEPTH} levels")
    try:
        return json.loads(text)
    except (ValueError, RecursionError) as err:  # ValueError: bad JSON, or a 5000-digit number
        raise InputError(source, f"{what} is not valid JSON ({' '.join(str(err).split())[:80]})") from None


def read_json(path: str | os.PathLike, what: str = "JSON file", max_bytes: int = MAX_JSON_BYTES):
    """A JSON file, size and nesting bounded, read only if it is a regular file."""
    path = regular_file(path, what, max_bytes)
    try:
        return loads_json(path.read_bytes(), path, what)
    except OSError as err:
        raise InputError(path, f"{what} cannot be read ({err.strerror or err})") from None


def image_size(path: str | os.PathLike) -> tuple[int, int]:
    """(width, height) an image file declares, read from its header only (Pillow opens lazily)."""
    import warnings
    from PIL import Image, UnidentifiedImageError

    path = regular_file(path, "image", MAX_IMAGE_BYTES)
    try:
        with warnings.catch_warnings():  # Pillow's own bomb warning would break the one-line error
            warnings.simplefilter("ignore")
            with Image.open(path) as img:
                return int(img.size[0]), int(img.size[1])
    except Image.DecompressionBombError:
        raise InputError(path, f"image declares more than {MAX_IMAGE_PIXELS} pixels") from None
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as err:
        raise InputError(path, f"not a readable image ({type(err).__name__})") from None


def check_image(path: str | os.PathLike, max_pixels: int = MAX_IMAGE_PIXELS) -> tuple[int, int]:
    """The header's (width, height), refused above the pixel limit before anything is decoded."""
    w, h = image_size(path)
    if w <= 0 or h <= 0 or w > MAX_IMAGE_SIDE or h > MAX_IMAGE_SIDE or w * h > max_pixels:
        raise InputError(
            path, f"image of {w} x {h} pixels is too large (at most {max_pixels} pixels, {MAX_IMAGE_SIDE} a side)"
        )
    return w, h


def read_image(path: str | os.PathLike, flags: int | None = None, max_pixels: int = MAX_IMAGE_PIXELS):
    """``cv2.imread`` after the header's size passed ``check_image``; InputError if unreadable."""
    import cv2

    check_image(path, max_pixels)
    img = cv2.imread(str(path), cv2.IMREAD_COLOR if flags is None else flags)
    if img is None:
        raise InputError(path, "cannot read image")
    return img
