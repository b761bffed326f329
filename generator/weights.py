"""Model weights as one ``.safetensors`` file with the model's config in its metadata.

Metadata keys: ``format`` = "dance2video", ``format_version``, ``kind`` (which model),
``config`` (JSON of the model's dataclass config) and any extra JSON strings. Nothing is
ever unpickled.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from .errors import InputError, atomic_path

FORMAT = "dance2video"
FORMAT_VERSION = 1


def save_weights(path: str | os.PathLike, tensors: dict[str, torch.Tensor], kind: str,
                 config: dict[str, Any], extra: dict[str, Any] | None = None,
                 dtype: torch.dtype | None = None) -> None:
    """Write tensors (optionally cast, e.g. to fp16 for shipping) atomically."""
    meta = {"format": FORMAT, "format_version": str(FORMAT_VERSION), "kind": kind,
            "config": json.dumps(config, sort_keys=True)}
    for k, v in (extra or {}).items():
        meta[k] = json.dumps(v, sort_keys=True)
    out, seen = {}, set()
    for name, t in tensors.items():
        t = t.detach().cpu()
        if dtype is not None and t.is_floating_point():
            t = t.to(dtype)
        t = t.contiguous()
        if t.untyped_storage().data_ptr() in seen:   # tied weights: safetensors refuses shared storage
            t = t.clone()
        seen.add(t.untyped_storage().data_ptr())
        out[name] = t
    with atomic_path(path) as tmp:
        save_file(out, str(tmp), metadata=meta)


def read_metadata(path: str | os.PathLike) -> dict[str, str]:
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "weights file not found")
    try:
        with safe_open(str(path), framework="pt") as f:
            return dict(f.metadata() or {})
    except (SafetensorError, OSError, ValueError) as err:
        raise InputError(path, f"not a readable safetensors weights file ({err})") from None


def load_weights(path: str | os.PathLike, kind: str,
                 dtype: torch.dtype = torch.float32) -> tuple[dict[str, torch.Tensor], dict, dict]:
    """Return (tensors, config, extra metadata) after checking format, version and kind."""
    path = Path(path)
    meta = read_metadata(path)
    if meta.get("format") != FORMAT:
        raise InputError(path, f"not a dance2video weights file (no '{FORMAT}' format tag)")
    try:
        version = int(meta.get("format_version", "-1"))
    except ValueError:
        version = -1
    if version < 1 or version > FORMAT_VERSION:
        raise InputError(path, f"weights format version {meta.get('format_version')!r} is not supported "
                               f"(this build reads up to {FORMAT_VERSION})")
    if meta.get("kind") != kind:
        raise InputError(path, f"holds a {meta.get('kind')!r} model, expected a {kind!r} model")
    try:
        config = json.loads(meta["config"])
        extra = {k: json.loads(v) for k, v in meta.items()
                 if k not in ("format", "format_version", "kind", "config")}
    except (KeyError, ValueError, RecursionError) as err:   # ValueError: bad JSON, or a 5000-digit number
        raise InputError(path, f"weights metadata is damaged ({type(err).__name__}: {err})") from None
    if not isinstance(config, dict):
        raise InputError(path, f"weights metadata is damaged (config is a {type(config).__name__}, not a mapping)")
    try:
        tensors = {}
        with safe_open(str(path), framework="pt") as f:
            for name in f.keys():
                t = f.get_tensor(name)
                # Copies: safetensors tensors are backed by the mmapped file, and a later in-place
                # rewrite of that file would then crash the process (SIGBUS) when they are read.
                tensors[name] = t.to(dtype, copy=True) if t.is_floating_point() else t.clone()
    except (SafetensorError, OSError, ValueError, RuntimeError) as err:
        raise InputError(path, f"weights file is truncated or damaged ({err})") from None
    return tensors, config, extra


def load_into(module: torch.nn.Module, tensors: dict[str, torch.Tensor], path) -> None:
    """``load_state_dict`` with a one-line error naming the file on any mismatch."""
    own = module.state_dict()
    missing = sorted(set(own) - set(tensors))
    unexpected = sorted(set(tensors) - set(own))
    if missing or unexpected:
        raise InputError(path, f"weights do not fit the model: missing {missing[:3]}, unexpected {unexpected[:3]}")
    for name, t in tensors.items():
        if tuple(t.shape) != tuple(own[name].shape):
            raise InputError(path, f"weights do not fit the model: {name} has shape {tuple(t.shape)}, "
                                   f"model wants {tuple(own[name].shape)}")
    module.load_state_dict(tensors)
