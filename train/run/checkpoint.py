"""Resumable training runs: atomic checkpoints, a CSV log that survives resume, stop signals.

A run folder holds ``checkpoint.safetensors`` (and the one before it as
``checkpoint.prev.safetensors``, the fallback when the newest is unreadable). One file holds
everything needed to continue exactly: model tensors, optimizer state, scheduler (or any
``state_dict()``/``load_state_dict()`` object, e.g. a GradScaler, or a ``torch.Generator``)
state, the step, the caller's ``extra`` JSON and the RNG states (torch CPU and CUDA, numpy's
global RNG, python ``random``). Tensors are safetensors entries; everything else is JSON in
the metadata. Nothing is ever pickled. A SHA-256 over tensors and metadata tells a damaged
file from a good one.

Under ``torch.distributed`` call ``save_checkpoint``/``load_checkpoint`` on EVERY rank: rank 0
writes the checkpoint, other ranks write only their own RNG state
(``rng.rank<R>.safetensors``, matched to the checkpoint by step). Saving uses no collective, so
a caller that only saves on rank 0 never hangs (its other ranks just keep their RNG); loading
all-reduces the step found, so every rank must load, and ranks that see different checkpoints
(a run folder not shared between nodes) get an InputError instead of silently diverging.

Typical loop::

    stop = StopFlag()
    resumed = load_checkpoint(run, {"model": net}, {"opt": opt}, {"sched": sched}) if args.resume else None
    step = resumed[0] if resumed else 0
    while step < total and not stop.requested:
        ...; step += 1
        if step % every == 0: save_checkpoint(run, step, {"model": net}, {"opt": opt}, {"sched": sched})
    save_checkpoint(run, step, ...)   # also on stop
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from generator.contract.errors import InputError

from generator.contract.files import atomic_path
from generator.contract.inputs import loads_json
from train.run.runlog import CsvLog, StopFlag

__all__ = [
    "save_checkpoint",
    "load_checkpoint",
    "read_checkpoint",
    "prepare_run_dir",
    "CsvLog",
    "StopFlag",
    "CHECKPOINT",
    "PREVIOUS",
]

FORMAT = "dance2video-checkpoint"
FORMAT_VERSION = 1
CHECKPOINT = "checkpoint.safetensors"
PREVIOUS = "checkpoint.prev.safetensors"


# ---------------------------------------------------------------------------------------------
# Generic state <-> (JSON, tensors) encoding. Dicts keep non-string keys, tuples stay tuples.


def _encode(obj: Any, path: str, tensors: dict[str, torch.Tensor]) -> Any:
    if isinstance(obj, torch.Tensor):
        key = path
        n = 1
        while key in tensors:
            key, n = f"{path}#{n}", n + 1
        t = obj.detach()
        t = t.cpu() if t.device.type != "cpu" else t.clone()
        tensors[key] = t.contiguous()
        return {"__tensor__": key}
    if isinstance(obj, np.ndarray):
        ref = _encode(
            torch.from_numpy(np.frombuffer(np.ascontiguousarray(obj).tobytes(), np.uint8).copy()), path, tensors
        )
        return {"__ndarray__": ref["__tensor__"], "dtype": obj.dtype.str, "shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, torch.Generator):
        return {"__generator__": _encode(obj.get_state(), path, tensors)}
    if isinstance(obj, dict):
        if all(isinstance(k, str) and not k.startswith("__") for k in obj):
            return {k: _encode(v, f"{path}/{k}", tensors) for k, v in obj.items()}
        return {
            "__items__": [
                [_encode(k, f"{path}/key", tensors), _encode(v, f"{path}/{k}", tensors)] for k, v in obj.items()
            ]
        }
    if isinstance(obj, tuple):
        return {"__tuple__": [_encode(v, f"{path}/{i}", tensors) for i, v in enumerate(obj)]}
    if isinstance(obj, list):
        return [_encode(v, f"{path}/{i}", tensors) for i, v in enumerate(obj)]
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise TypeError(f"checkpoint state at {path!r} holds a {type(obj).__name__}, which cannot be stored without pickle")


def _decode(obj: Any, tensors: dict[str, torch.Tensor], used: set | None = None) -> Any:
    """The state from its JSON. Each tensor is referenced once (``_encode`` gives every
    occurrence its own key): a 9 MB file whose JSON names one tensor a thousand times as an
    array would otherwise copy it a thousand times."""
    used = set() if used is None else used

    def tensor(key) -> torch.Tensor:
        if not isinstance(key, str) or key not in tensors:
            raise KeyError(f"no tensor {key!r:.80}")
        if key in used:
            raise ValueError(f"tensor {key!r:.80} is referenced more than once")
        used.add(key)
        return tensors[key]

    if isinstance(obj, list):
        return [_decode(v, tensors, used) for v in obj]
    if not isinstance(obj, dict):
        return obj
    if "__tensor__" in obj:
        return tensor(obj["__tensor__"])
    if "__ndarray__" in obj:
        t = tensor(obj["__ndarray__"])
        dtype = np.dtype(obj["dtype"])
        if dtype.hasobject or not isinstance(obj["shape"], list):
            raise ValueError(f"array {obj['__ndarray__']!r:.80} has dtype {dtype} and shape {obj['shape']!r:.80}")
        raw = t.numpy().tobytes()
        return np.frombuffer(raw, dtype).reshape(obj["shape"]).copy()
    if "__generator__" in obj:
        return {"__generator_state__": _decode(obj["__generator__"], tensors, used)}
    if "__items__" in obj:
        return {_decode(k, tensors, used): _decode(v, tensors, used) for k, v in obj["__items__"]}
    if "__tuple__" in obj:
        return tuple(_decode(v, tensors, used) for v in obj["__tuple__"])
    return {k: _decode(v, tensors, used) for k, v in obj.items()}


def _digest(tensors: dict[str, torch.Tensor], state_json: str) -> str:
    h = hashlib.sha256(state_json.encode())
    for key in sorted(tensors):
        t = tensors[key].contiguous()
        h.update(key.encode())
        h.update(str((str(t.dtype), tuple(t.shape))).encode())
        if t.numel():
            h.update(memoryview(t.reshape(-1).view(torch.uint8).numpy()))
    return h.hexdigest()


# ---------------------------------------------------------------------------------------------
# RNG states


def _rng_state() -> dict[str, Any]:
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    cuda = state.get("cuda")
    if cuda and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(cuda)


def _restore_rng(state: dict[str, Any], path: Path) -> None:
    try:
        _set_rng_state(state)
    except (KeyError, ValueError, TypeError, RuntimeError) as err:
        raise InputError(path, f"checkpoint RNG state is damaged ({type(err).__name__}: {err})") from None


# ---------------------------------------------------------------------------------------------
# Files


def _rank() -> tuple[int, int]:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_rotating(path: Path, previous: Path, kind: str, step: int, state: dict[str, Any]) -> None:
    """Write ``path`` atomically, moving the old one to ``previous``; a good file always exists."""
    # Temporaries of a killed earlier save are swept by atomic_path (their process is gone).
    tensors: dict[str, torch.Tensor] = {}
    state_json = json.dumps(_encode(state, "", tensors))
    meta = {
        "format": FORMAT,
        "format_version": str(FORMAT_VERSION),
        "kind": kind,
        "step": str(int(step)),
        "state": state_json,
        "sha256": _digest(tensors, state_json),
    }
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata=meta)
        _fsync(tmp)
        if path.exists():
            os.replace(path, previous)
    try:
        _fsync(path.parent)
    except OSError:
        pass


def _read(path: Path, kind: str) -> tuple[int, dict[str, Any]]:
    """(step, decoded state) of one checkpoint file; InputError when foreign or damaged."""
    try:
        tensors = {}
        with safe_open(str(path), framework="pt") as f:
            meta = dict(f.metadata() or {})
            if meta.get("format") != FORMAT:
                raise InputError(path, f"not a dance2video checkpoint (no '{FORMAT}' format tag)")
            for key in f.keys():
                tensors[key] = f.get_tensor(key).clone()  # not backed by the mmapped file
    except (SafetensorError, OSError, ValueError, RuntimeError) as err:
        if isinstance(err, InputError):
            raise
        raise InputError(path, f"checkpoint is truncated or damaged ({err})") from None
    try:
        version = int(meta.get("format_version", "-1"))
    except ValueError:
        version = -1
    if not 1 <= version <= FORMAT_VERSION:
        raise InputError(path, f"checkpoint format version {meta.get('format_version')!r} is not supported")
    if meta.get("kind") != kind:
        raise InputError(path, f"is a {meta.get('kind')!r} checkpoint, expected {kind!r}")
    state_json = meta.get("state", "")
    if _digest(tensors, state_json) != meta.get("sha256"):
        raise InputError(path, "checkpoint is damaged (checksum mismatch)")
    try:
        step = int(meta["step"])
        state = _decode(loads_json(state_json, path, "checkpoint state"), tensors)
    except (KeyError, ValueError, TypeError, RecursionError, AttributeError) as err:
        if isinstance(err, InputError):
            raise
        raise InputError(path, f"checkpoint metadata is damaged ({type(err).__name__}: {err})") from None
    expected = {"run": ("models", "optimizers", "schedulers", "extra", "rng"), "rng": ("rng",)}[kind]
    if not isinstance(state, dict) or not all(isinstance(state.get(k), dict) for k in expected):
        raise InputError(path, "checkpoint metadata is damaged (missing parts of the run state)")
    return step, state


def _read_newest(path: Path, previous: Path, kind: str) -> tuple[int, dict[str, Any], Path] | None:
    errors = []
    for candidate in (path, previous):
        if not candidate.is_file():
            continue
        try:
            step, state = _read(candidate, kind)
            if errors:
                warnings.warn(f"{errors[0]}; resuming from the previous checkpoint {candidate}")
            return step, state, candidate
        except InputError as err:
            errors.append(str(err))
    if errors:
        raise InputError(path, "no readable checkpoint: " + "; ".join(errors))
    return None


def _check_ranks_agree(step: int, run_dir: Path) -> None:
    """All ranks resume from the same step, or none does (a run folder not shared between nodes)."""
    rank, world = _rank()
    if world <= 1:
        return
    device = (
        torch.device("cuda", torch.cuda.current_device())
        if torch.distributed.get_backend() == "nccl"
        else torch.device("cpu")
    )
    lo = torch.tensor([step], dtype=torch.int64, device=device)
    hi = lo.clone()
    torch.distributed.all_reduce(lo, op=torch.distributed.ReduceOp.MIN)
    torch.distributed.all_reduce(hi, op=torch.distributed.ReduceOp.MAX)
    if lo.item() != hi.item():
        raise InputError(
            run_dir,
            f"rank {rank} found the checkpoint of step {step}, but the ranks disagree "
            f"(steps {lo.item()}..{hi.item()}; -1 = none): the run folder must be on a "
            f"file system all nodes share",
        )


def _unwrap(model: torch.nn.Module) -> torch.nn.Module:
    return model.module if isinstance(model, torch.nn.parallel.DistributedDataParallel) else model


def _state_of(obj: Any) -> Any:
    return obj if isinstance(obj, torch.Generator) else obj.state_dict()


def save_checkpoint(
    run_dir: str | os.PathLike,
    step: int,
    models: dict[str, torch.nn.Module],
    optimizers: dict[str, torch.optim.Optimizer],
    schedulers: dict[str, Any] | None = None,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Atomically write the run state at ``step``; returns the path written (call on every rank)."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    rank, world = _rank()
    if rank != 0:
        path = run_dir / f"rng.rank{rank}.safetensors"
        _write_rotating(path, run_dir / f"rng.rank{rank}.prev.safetensors", "rng", step, {"rng": _rng_state()})
        return path
    state = {
        "models": {name: _unwrap(m).state_dict() for name, m in models.items()},
        "optimizers": {name: opt.state_dict() for name, opt in optimizers.items()},
        "schedulers": {name: _state_of(s) for name, s in (schedulers or {}).items()},
        "extra": dict(extra or {}),
        "rng": _rng_state(),
        "world": world,
    }
    path = run_dir / CHECKPOINT
    _write_rotating(path, run_dir / PREVIOUS, "run", step, state)
    return path


def prepare_run_dir(run_dir: str | os.PathLike, resume: bool, overwrite: bool = False) -> Path:
    """Refuse to start a new run over an earlier one's checkpoint or log unless told: ``resume``
    continues it, ``overwrite`` removes its checkpoints, RNG files and log first (a run started
    over them would destroy the checkpoints and append a second copy of each step to the log)."""
    run_dir = Path(run_dir)
    if resume and overwrite:
        raise InputError(run_dir, "--resume and --overwrite exclude each other")
    if run_dir.exists() and not run_dir.is_dir():
        raise InputError(run_dir, "run folder is a file")
    earlier = [p for p in (run_dir / CHECKPOINT, run_dir / PREVIOUS, run_dir / "log.csv") if p.exists()]
    earlier += sorted(run_dir.glob("rng.rank*.safetensors")) if run_dir.is_dir() else []
    if earlier and not (resume or overwrite):
        raise InputError(
            run_dir,
            f"holds an earlier run ({earlier[0].name}): continue it with --resume, "
            f"or start afresh with --overwrite (its checkpoints and log are removed)",
        )
    if overwrite and _rank()[0] == 0:
        for p in earlier:
            p.unlink(missing_ok=True)
    return run_dir


def stopped_status() -> int:
    """The exit status of a training command: 128 + the signal that stopped it (SIGTERM 143,
    SIGINT 130) after its checkpoint was saved, else 0. A stopped run is not a finished one."""
    sig = StopFlag.last_signal
    if sig is None:
        return 0
    import signal
    import sys

    print(f"stopped by {signal.Signals(sig).name} after saving a checkpoint; continue with --resume", file=sys.stderr)
    return 128 + int(sig)


def read_checkpoint(path: str | os.PathLike) -> tuple[int, dict[str, Any]]:
    """(step, state) of one checkpoint file, checked; for tools and tests (InputError if bad)."""
    return _read(Path(path), "run")


def load_checkpoint(
    run_dir: str | os.PathLike,
    models: dict[str, torch.nn.Module],
    optimizers: dict[str, torch.optim.Optimizer],
    schedulers: dict[str, Any] | None = None,
    optional: tuple[str, ...] = (),
) -> tuple[int, dict[str, Any]] | None:
    """Restore the newest readable checkpoint; (step, extra), or None when the run has none.

    ``optional``: models and optimizers a resumed run may add (a new loss term's network); one
    the checkpoint lacks starts afresh, with a warning.

    Under torch.distributed every rank must call it (it checks that all ranks found the same step).
    """
    run_dir = Path(run_dir)
    found = _read_newest(run_dir / CHECKPOINT, run_dir / PREVIOUS, "run")
    _check_ranks_agree(-1 if found is None else found[0], run_dir)
    if found is None:
        return None
    step, state, path = found
    fresh = {
        n
        for n in optional
        if (n in models or n in optimizers) and n not in state["models"] and n not in state["optimizers"]
    }
    if fresh:
        warnings.warn(f"{path}: no saved state for {sorted(fresh)}; they start afresh")
        models = {k: v for k, v in models.items() if k not in fresh}
        optimizers = {k: v for k, v in optimizers.items() if k not in fresh}
    # Check that everything fits before changing anything.
    for name, model in models.items():
        saved = state["models"].get(name)
        if saved is None:
            raise InputError(path, f"checkpoint has no model {name!r} (it has {sorted(state['models'])})")
        own = _unwrap(model).state_dict()
        missing, unexpected = sorted(set(own) - set(saved)), sorted(set(saved) - set(own))
        if missing or unexpected:
            raise InputError(
                path, f"model {name!r} does not fit the checkpoint: missing {missing[:3]}, unexpected {unexpected[:3]}"
            )
        for key, t in saved.items():
            if tuple(t.shape) != tuple(own[key].shape):
                raise InputError(
                    path,
                    f"model {name!r}: {key} has shape {tuple(t.shape)} in the checkpoint, "
                    f"the model wants {tuple(own[key].shape)}",
                )
    for group, objs in (("optimizers", optimizers), ("schedulers", schedulers or {})):
        for name in objs:
            if name not in state[group]:
                raise InputError(path, f"checkpoint has no {group[:-1]} {name!r}")
    _restore_rng(state["rng"], path)
    try:
        for name, model in models.items():
            _unwrap(model).load_state_dict(state["models"][name])
        for name, opt in optimizers.items():
            opt.load_state_dict(state["optimizers"][name])
        for name, obj in (schedulers or {}).items():
            saved = state["schedulers"][name]
            if isinstance(obj, torch.Generator):
                obj.set_state(saved["__generator_state__"])
            elif hasattr(obj, "is_enabled") and (not saved or not obj.is_enabled()):
                continue  # a GradScaler that was or is disabled has no state to restore
            else:
                obj.load_state_dict(saved)
    except (ValueError, KeyError, RuntimeError, TypeError) as err:
        raise InputError(path, f"checkpoint does not fit this run ({err})") from None
    rank, _ = _rank()
    if rank != 0:  # this rank's own RNG file of the same step (a missing or bad one only warns)
        candidates = []
        for name in (f"rng.rank{rank}.safetensors", f"rng.rank{rank}.prev.safetensors"):
            try:
                candidates.append((*_read(run_dir / name, "rng"), run_dir / name))
            except InputError:
                pass
        match = [c for c in candidates if c[0] == step]
        if match:
            _restore_rng(match[0][1]["rng"], match[0][2])
        else:
            warnings.warn(f"rank {rank}: no RNG state saved for step {step}; this rank's RNG is not restored")
    return step, state["extra"]
