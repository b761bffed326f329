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

from generator.contract.config_check import check_config, check_extra
from generator.contract.constants import N_FEATURES
from generator.contract.errors import InputError
from generator.contract.files import atomic_path
from generator.contract.inputs import loads_json

FORMAT = "dance2video"
FORMAT_VERSION = 1


def save_weights(
    path: str | os.PathLike,
    tensors: dict[str, torch.Tensor],
    kind: str,
    config: dict[str, Any],
    extra: dict[str, Any] | None = None,
    dtype: torch.dtype | None = None,
) -> None:
    """Write tensors (optionally cast, e.g. to fp16 for shipping) atomically."""
    meta = {
        "format": FORMAT,
        "format_version": str(FORMAT_VERSION),
        "kind": kind,
        "config": json.dumps(config, sort_keys=True),
    }
    for k, v in (extra or {}).items():
        meta[k] = json.dumps(strip_paths(v), sort_keys=True)
    out, seen = {}, set()
    for name, t in tensors.items():
        t = t.detach().cpu()
        if dtype is not None and t.is_floating_point():
            t = t.to(dtype)
        t = t.contiguous()
        if t.untyped_storage().data_ptr() in seen:  # tied weights: safetensors refuses shared storage
            t = t.clone()
        seen.add(t.untyped_storage().data_ptr())
        out[name] = t
    with atomic_path(path) as tmp:
        save_file(out, str(tmp), metadata=meta)


def strip_paths(value):
    """``value`` with every absolute path string cut to its file name: shipped weights must not
    carry the training machine's folders (``training.init``, ``dancer.source``, ``data``)."""
    if isinstance(value, dict):
        return {k: strip_paths(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strip_paths(v) for v in value]
    if (
        isinstance(value, str)
        and len(value) > 1
        and (os.path.isabs(value) or value.startswith("~"))
        and "\n" not in value
    ):
        return os.path.basename(value.rstrip("/\\")) or value
    return value


def _check_tensor(path: Path, name: str, t: torch.Tensor) -> None:
    """Refuse what would render garbage or break later with a traceback."""
    if t.is_floating_point() and t.numel() and not bool(torch.isfinite(t).all()):
        raise InputError(path, f"weights hold NaN or infinite values (tensor {name})")
    if name.endswith("feature_stats.mean") or name.endswith("feature_stats.std"):
        if tuple(t.shape) != (N_FEATURES,):
            raise InputError(path, f"{name} has shape {tuple(t.shape)}, expected ({N_FEATURES},)")
        if name.endswith("std") and not bool((t > 0).all()):
            raise InputError(path, f"{name} must be positive")


def read_metadata(path: str | os.PathLike) -> dict[str, str]:
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "weights file not found")
    try:
        with safe_open(str(path), framework="pt") as f:
            return dict(f.metadata() or {})
    except (SafetensorError, OSError, ValueError) as err:
        raise InputError(path, f"not a readable safetensors weights file ({err})") from None


def load_weights(
    path: str | os.PathLike, kind: str, dtype: torch.dtype = torch.float32
) -> tuple[dict[str, torch.Tensor], dict, dict]:
    """Return (tensors, config, extra metadata) after checking format, version, kind, the
    config's types and bounds (``generator.contract.config_check``) and that every tensor is finite."""
    path = Path(path)
    meta = read_metadata(path)
    if meta.get("format") != FORMAT:
        raise InputError(path, f"not a dance2video weights file (no '{FORMAT}' format tag)")
    try:
        version = int(meta.get("format_version", "-1"))
    except ValueError:
        version = -1
    if version < 1 or version > FORMAT_VERSION:
        raise InputError(
            path,
            f"weights format version {meta.get('format_version')!r} is not supported "
            f"(this build reads up to {FORMAT_VERSION})",
        )
    if meta.get("kind") != kind:
        raise InputError(path, f"holds a {meta.get('kind')!r} model, expected a {kind!r} model")
    if "config" not in meta:
        raise InputError(path, "weights metadata is damaged (no config)")
    config = loads_json(meta["config"], path, "weights config")
    extra = {
        k: loads_json(v, path, f"weights metadata {k[:40]}")
        for k, v in meta.items()
        if k not in ("format", "format_version", "kind", "config")
    }
    if not isinstance(config, dict):
        raise InputError(path, f"weights metadata is damaged (config is a {type(config).__name__}, not a mapping)")
    check_config(kind, config, path)  # types and bounds, before anything is built from it
    check_extra(kind, extra, path)
    try:
        tensors = {}
        with safe_open(str(path), framework="pt") as f:
            for name in f.keys():
                t = f.get_tensor(name)
                # Copies: safetensors tensors are backed by the mmapped file, and a later in-place
                # rewrite of that file would then crash the process (SIGBUS) when they are read.
                tensors[name] = t.to(dtype, copy=True) if t.is_floating_point() else t.clone()
                _check_tensor(path, name, tensors[name])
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
            raise InputError(
                path,
                f"weights do not fit the model: {name} has shape {tuple(t.shape)}, "
                f"model wants {tuple(own[name].shape)}",
            )
    module.load_state_dict(tensors)
