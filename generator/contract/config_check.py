"""Check a config read from a weights file before anything is built from it.

A ``.safetensors`` header is user input: ``n_downsample: 100000`` or ``ngf: 1e7`` must not
reach a constructor (tens of GB), nor ``ngf: "16"`` a TypeError traceback. ``check_config``
holds one schema per config dataclass (kept here, not as field metadata, so that adding a
field to a dataclass needs no change here): known fields get their own type and bounds;
fields this module does not know get a generic check (ints bounded, floats finite, bools
bool, short strings, short lists). Each config dataclass registers itself (``register``, where
it is defined): its schema is then derived from its fields' types, with the ranges below, and a
range naming no field fails at import, so the two cannot drift. ``build_checked`` then builds the network on
a torch function mode that counts every tensor its constructors ask for and stops before
the count passes a bound (no memory taken), and checks its tensor shapes against
the file. The renderer's full-resolution activation (frame size squared times its widest
channel count at that resolution) is bounded too; its MACs are at most parameters times
pixels, so these two bounds bound the work of a frame.

Schemas are named by the weights ``kind`` (the renderer's config nests its network's), so
this module imports neither ``renderer`` nor ``train``.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any, Callable

from generator.contract.constants import N_FEATURES
from generator.contract.errors import InputError

MAX_PARAMS = 50_000_000  # 200 MB in fp32: far beyond any model of this project
MAX_ACTIVATION_BYTES = 128 << 20  # a renderer's full-resolution activation, fp32 (shipped: 5 MB)
GENERIC_INT = 1 << 20
GENERIC_FLOAT = 1e9
GENERIC_STR = 64
GENERIC_LIST = 1024


@dataclass(frozen=True)
class Int:
    lo: int
    hi: int


@dataclass(frozen=True)
class Float:
    lo: float
    hi: float


@dataclass(frozen=True)
class Bool:
    pass


@dataclass(frozen=True)
class Str:
    choices: tuple[str, ...] | None = None


@dataclass(frozen=True)
class List:
    item: Any
    lo: int = 0
    hi: int = GENERIC_LIST


@dataclass(frozen=True)
class Nested:
    schema: str


@dataclass(frozen=True)
class Maybe:
    """The spec, or null."""

    spec: Any


LAMBDA = Float(0.0, 1e4)

SCHEMAS: dict[str, dict[str, Any]] = {
    # generator.model.GeneratorConfig (kind "generator")
    "generator": {
        "n_features": Int(N_FEATURES, N_FEATURES),
        "d_model": Int(4, 1024),
        "n_heads": Int(1, 64),
        "n_layers": Int(1, 32),
        "d_ff": Int(1, 8192),
        "dropout": Float(0.0, 1.0),
        "z_init": Int(1, 1024),
        "vae_hidden": Int(1, 8192),
        "conv_channels": List(Int(1, 1024), 1, 8),
        "d_w": Int(1, 1024),
        "style_heads": Int(1, 64),
        "lstm_hidden": Int(1, 4096),
        "lstm_layers": Int(1, 16),
        "window": Int(2, 3600),
        "fps": Float(1.0, 240.0),
        "lambda_rcon_init": LAMBDA,
        "lambda_kl_init": LAMBDA,
        "lambda_style": LAMBDA,
        "lambda_velocity": LAMBDA,
        "lambda_speed": LAMBDA,
        "lambda_kinetic": LAMBDA,
        "kinetic_eps": Float(0.0, 1.0),
        "margin": Float(0.0, 100.0),
        "residual_init": Bool(),
        "style_gain": Float(0.0, 1e3),
        "styles": List(Str(), 0, 1024),
        "kinematic": Bool(),
        "lambda_adv": LAMBDA,
        "lambda_style_cls": LAMBDA,
        "lambda_spread": LAMBDA,
        "lambda_feet": LAMBDA,
        "lambda_accel": LAMBDA,
        "lambda_root": LAMBDA,
        "lambda_spectrum": LAMBDA,
        "lambda_travel": LAMBDA,
        "travel_lags": List(Int(1, 3600), 0, 8),
        "z_noise": Int(0, 1024),
        "noise_spans": Int(1, 64),
        "lambda_prior": LAMBDA,
        "moves": Int(0, 4096),
        "lambda_moves": LAMBDA,
        "lambda_follow": LAMBDA,
        # fields of removed experiments that files written before 2026-12-24 still hold (ignored on load)
        "best_of": Int(1, 64),
        "noise_posterior": Bool(),
        "lambda_kl_noise": LAMBDA,
        "move_codebook": Str(("mean", "medoid")),
        "move_guide": Str(("motion", "shape")),
        "home_pull": Float(0.0, 1.0),
    },
    # renderer.render.RendererConfig (kind "renderer")
    "renderer": {
        "size": Int(16, 2048),
        "label_mode": Str(("rgb", "limbs", "fields")),
        "net": Nested("renderer.net"),
        "generator": Nested("renderer.net"),
    },  # the name of "net" in files written before 2026-12-15
    # renderer.networks.RendererNetConfig
    "renderer.net": {
        "label_channels": Int(1, 64),
        "output_channels": Int(1, 4),
        "temporal": Bool(),
        "ngf": Int(1, 256),
        "n_downsample": Int(0, 8),
        "n_blocks": Int(0, 32),
        "max_channels": Int(1, 1024),
        "outer_kernel": Int(1, 15),
        "upsample": Str(("transpose", "resize")),
        "padding": Str(("reflect", "zeros")),
        "local_enhancer": Bool(),
        "ngf_local": Int(1, 256),
        "composite": Bool(),
        "background_size": Int(16, 2048),
        "texture_channels": Int(0, 64),
        "texture_size": Int(16, 2048),
        "input_rank": Int(0, 1024),
        "fine_skip": Bool(),
        "exemplar_channels": Int(0, 64),
        "face_window": Float(0.0, 1.0),
        "ngf_face": Int(1, 256),
    },
    # The weights' other metadata entries (``load_weights``' extra), by kind: what the loaders
    # read from them is typed here; the rest gets the generic check.
    "extra.renderer": {"dancer": Nested("extra.dancer")},
    "extra.dancer": {"pose_stats": Maybe(Nested("pose_stats"))},
    # renderer.posenorm.PoseStats
    "pose_stats": {
        "far_y": Float(-1e5, 1e5),
        "near_y": Float(-1e5, 1e5),
        "far_height": Float(0.0, 1e5),
        "near_height": Float(0.0, 1e5),
        "centre_x": Float(-1e5, 1e5),
        "size": List(Int(1, 1 << 14), 2, 2),
    },
    "extra.generator": {
        "styles": List(Str(), 1, 1024),
        "layout": Maybe(Nested("layout")),
        "foot_slide": Maybe(List(Float(0.0, 10.0), 1, 1024)),
        "foot_step": Maybe(Nested("foot_step")),
        "amplitude": Maybe(Nested("amplitude")),
    },
    "layout": {"centre": List(Float(-10.0, 10.0), 2, 2), "height": Float(1e-3, 10.0)},
}
OLD_NAMES = {
    "renderer": ("generator",),  # entries files written before a rename or a removal still hold
    "generator": ("best_of", "noise_posterior", "lambda_kl_noise", "move_codebook", "move_guide"),
}
DEFAULTS: dict[str, dict[str, Any]] = {}  # a registered config's field defaults, by schema name
UNBOUNDED: dict[str, list[str]] = {}  # its number fields without a range (they get the generic one)


def _spec_of(annotation: str):
    """The spec of a field of this annotation (as ``from __future__ import annotations`` keeps it)."""
    kind = annotation.replace(" ", "").split("|")[0]
    if kind == "bool":
        return Bool()
    if kind == "int":
        return Int(-GENERIC_INT, GENERIC_INT)
    if kind == "float":
        return Float(-GENERIC_FLOAT, GENERIC_FLOAT)
    if kind == "str":
        return Str()
    if kind.startswith(("tuple", "list")):
        return List(None)
    return None  # anything else: the generic check


def register(name: str, cls, nested: dict[str, str] | None = None) -> None:
    """Derive schema ``name`` from the dataclass ``cls``: each field checked as its type says,
    within its range in SCHEMAS (``nested``: fields that hold another registered config).
    A range for a field ``cls`` lacks raises here, when the dataclass's module is imported."""
    import dataclasses

    fields = {f.name: f for f in dataclasses.fields(cls)}
    limits = SCHEMAS.get(name, {})
    stale = sorted(set(limits) - set(fields) - set(OLD_NAMES.get(name, ())))
    if stale:
        raise RuntimeError(f"config_check: {name} ranges name no field of {cls.__name__}: {', '.join(stale)}")
    nested = nested or {}
    schema = {k: v for k, v in limits.items() if k not in fields}  # old names
    for key, f in fields.items():
        schema[key] = Nested(nested[key]) if key in nested else limits.get(key, _spec_of(str(f.type)))
    SCHEMAS[name] = schema
    UNBOUNDED[name] = [
        k
        for k, f in fields.items()
        if k not in limits and k not in nested and isinstance(_spec_of(str(f.type)), (Int, Float))
    ]
    DEFAULTS[name] = {k: f.default for k, f in fields.items() if f.default is not dataclasses.MISSING}


def register_schema(name: str, fields: dict[str, Any]) -> None:
    """Schema ``name``: a mapping of these keys, each checked by its spec."""
    SCHEMAS[name] = dict(fields)


def register_table(name: str, cls, spec) -> None:
    """Schema ``name`` of a table keyed by the fields of the dataclass ``cls``, each holding
    ``spec`` (e.g. a list of one value a style)."""
    import dataclasses

    register_schema(name, {f.name: spec for f in dataclasses.fields(cls)})


def _default(name: str, key: str, fallback):
    return DEFAULTS.get(name, {}).get(key, fallback)


EXTRA_DEPTH = 8  # nesting of a metadata entry (a training summary nests ~4 deep)
EXTRA_STR = 1 << 16
EXTRA_LIST = 1 << 16


def _fail(source, where: str, problem: str):
    if where.startswith("metadata "):
        raise InputError(source, f"weights {where}: {problem}")
    raise InputError(source, f"weights config {where}: {problem}")


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _check_value(source, where: str, spec, v, depth: int = 0) -> None:
    if isinstance(spec, Maybe):
        if v is not None:
            _check_value(source, where, spec.spec, v, depth)
    elif isinstance(spec, Int):
        if not _is_int(v):
            _fail(source, where, f"must be an integer, got {type(v).__name__} {v!r:.40}")
        if not spec.lo <= v <= spec.hi:
            _fail(source, where, f"{v} is out of range [{spec.lo}, {spec.hi}]")
    elif isinstance(spec, Float):
        if not (_is_int(v) or isinstance(v, float)):
            _fail(source, where, f"must be a number, got {type(v).__name__} {v!r:.40}")
        if not (math.isfinite(v) and spec.lo <= v <= spec.hi):
            _fail(source, where, f"{v} is out of range [{spec.lo}, {spec.hi}]")
    elif isinstance(spec, Bool):
        if not isinstance(v, bool):
            _fail(source, where, f"must be true or false, got {type(v).__name__} {v!r:.40}")
    elif isinstance(spec, Str):
        if not isinstance(v, str) or len(v) > GENERIC_STR or not v.isprintable():
            _fail(source, where, f"must be a short string, got {type(v).__name__} {v!r:.40}")
        if spec.choices is not None and v not in spec.choices:
            _fail(source, where, f"{v!r} is not one of {', '.join(spec.choices)}")
    elif isinstance(spec, List):
        if not isinstance(v, list):
            _fail(source, where, f"must be a list, got {type(v).__name__}")
        if not spec.lo <= len(v) <= spec.hi:
            _fail(source, where, f"has {len(v)} items, expected {spec.lo} to {spec.hi}")
        for i, item in enumerate(v):
            _check_value(source, f"{where}[{i}]", spec.item, item, depth + 1)
    elif isinstance(spec, Nested):
        if not isinstance(v, dict):
            _fail(source, where, f"must be a mapping, got {type(v).__name__}")
        # a table registered by the module that reads it (not imported: the generic bounds)
        _check_mapping(source, where + ".", SCHEMAS.get(spec.schema, {}), v, depth + 1)
    else:  # no schema for this field: the generic check
        _check_generic(source, where, v, depth)


def _check_generic(source, where: str, v, depth: int) -> None:
    if depth > (EXTRA_DEPTH if where.startswith("metadata ") else 4):
        _fail(source, where, "nests too deeply")
    if v is None or isinstance(v, bool):
        return
    if _is_int(v):
        if abs(v) > GENERIC_INT:
            _fail(source, where, f"{v} is out of range [-{GENERIC_INT}, {GENERIC_INT}]")
    elif isinstance(v, float):
        if not math.isfinite(v) or abs(v) > GENERIC_FLOAT:
            _fail(source, where, f"{v} is not a finite number of at most {GENERIC_FLOAT:g}")
    elif isinstance(v, str):
        if where.startswith("metadata "):  # notes, recipes: longer text than a config's names
            if len(v) > EXTRA_STR:
                _fail(source, where, f"is a string of {len(v)} characters (at most {EXTRA_STR})")
        else:
            _check_value(source, where, Str(), v)
    elif isinstance(v, list):
        if len(v) > (EXTRA_LIST if where.startswith("metadata ") else GENERIC_LIST):
            _fail(
                source,
                where,
                f"has {len(v)} items (at most {EXTRA_LIST if where.startswith('metadata ') else GENERIC_LIST})",
            )
        for i, item in enumerate(v):
            _check_generic(source, f"{where}[{i}]", item, depth + 1)
    elif isinstance(v, dict):
        _check_mapping(source, where + ".", {}, v, depth + 1)
    else:
        _fail(source, where, f"has an unsupported type {type(v).__name__}")


def _check_mapping(source, prefix: str, schema: dict, d: dict, depth: int) -> None:
    if len(d) > GENERIC_LIST:
        _fail(source, prefix.rstrip(".") or "config", f"has {len(d)} keys (at most {GENERIC_LIST})")
    for key, v in d.items():
        if not isinstance(key, str) or len(key) > GENERIC_STR:
            _fail(source, prefix + str(key)[:40], "is not a short field name")
        _check_value(source, prefix + key, schema.get(key), v, depth)


def check_extra(kind: str, extra: dict, source: str | os.PathLike | None = None) -> dict:
    """The weights' metadata entries besides the config: typed where a loader reads them
    (a ``dancer`` entry that is a list must not reach ``.get``), generic elsewhere."""
    schema = SCHEMAS.get(f"extra.{kind}", {})
    for key, v in extra.items():
        _check_value(source, f"metadata {key}", schema.get(key), v, 0)
    return extra


def check_config(kind: str, config: dict, source: str | os.PathLike | None = None) -> dict:
    """Raise ``InputError`` naming the field when ``config`` breaks its schema; return it."""
    if not isinstance(config, dict):
        raise InputError(source, f"weights config is a {type(config).__name__}, not a mapping")
    _check_mapping(source, "", SCHEMAS.get(kind, {}), config, 0)
    if kind == "generator":  # relations the constructors assert on
        d_model = config.get("d_model", _default("generator", "d_model", 64))
        for heads in ("n_heads", "style_heads"):
            n = config.get(heads, _default("generator", heads, 4))
            if d_model % n:
                _fail(source, heads, f"d_model {d_model} is not a multiple of {n}")
    net = config.get("net", config.get("generator")) if kind == "renderer" else None
    if isinstance(net, dict):
        g, size = net, config.get("size", _default("renderer", "size", 256))

        def get(key, fallback):
            return g.get(key, _default("renderer.net", key, fallback))

        widest = max(
            get("ngf", 16),
            get("ngf_local", 8) if get("local_enhancer", False) else 0,
            get("label_channels", 3) + get("output_channels", 3) + get("texture_channels", 0),
        )
        if size * size * widest * 4 > MAX_ACTIVATION_BYTES:
            _fail(
                source,
                "size",
                f"{size} px frames with {widest} channels need activations of "
                f"{size * size * widest * 4 >> 20} MB (at most {MAX_ACTIVATION_BYTES >> 20} MB)",
            )
    return config


def _numel(shape) -> int:
    n = 1
    for d in shape:
        n *= int(d)
    return n


class _OverBudget(Exception):
    pass


_FACTORY_NAMES = ("empty", "zeros", "ones", "randn", "rand", "full", "empty_strided")


def _budget_mode(limit: int):
    """A torch function mode that counts the numbers every factory call asks for (the tensors a
    module constructor creates) and stops the build before one would go over ``limit``. Cheaper
    than building on the meta device, whose first use imports sympy (~2 s a process)."""
    import torch
    from torch.overrides import TorchFunctionMode

    factories = {getattr(torch, n) for n in _FACTORY_NAMES}
    clones = {torch.clone, torch.Tensor.clone}

    class Budget(TorchFunctionMode):
        total = 0

        def add(self, n: int) -> None:
            if n < 0 or self.total + n > limit:
                raise _OverBudget(self.total + n)
            self.total += n

        def __torch_function__(self, func, types, args=(), kwargs=None):
            kwargs = kwargs or {}
            if func in factories:  # known before the call: counted before it allocates
                size = kwargs.get(
                    "size", args[0] if len(args) == 1 or func in (torch.full, torch.empty_strided) else args
                )
                try:
                    self.add(_numel((size,) if isinstance(size, int) else size))
                except (TypeError, ValueError):
                    pass
            elif func in clones and args and isinstance(args[0], torch.Tensor):  # deepcopy of layers
                self.add(args[0].numel())
            out = func(*args, **kwargs)
            if (
                func not in factories
                and func not in clones
                and isinstance(out, torch.Tensor)
                and out.layout == torch.strided
            ):
                ptrs = {a.untyped_storage().data_ptr() for a in args if isinstance(a, torch.Tensor)}
                if out.untyped_storage().data_ptr() not in ptrs:  # new memory (in-place ops return self)
                    self.add(out.numel())
            return out

    return Budget()


def build_checked(source, build: Callable[[], Any], tensors: dict | None = None, max_params: int = MAX_PARAMS):
    """``build()`` with every tensor its constructors create counted before it is allocated:
    refuse a network of more than ``max_params`` numbers, a config its constructors reject,
    and tensor shapes that differ from ``tensors`` (the file's). Returns the built network."""
    bad = (
        ValueError,
        TypeError,
        RuntimeError,
        AssertionError,
        KeyError,
        IndexError,
        ZeroDivisionError,
        OverflowError,
        NotImplementedError,
        MemoryError,
    )
    try:
        with _budget_mode(max_params):
            net = build()
    except _OverBudget as err:
        raise InputError(
            source, f"weights config asks for a network of more than {max_params:,} numbers ({err.args[0]:,} asked)"
        ) from None
    except bad as err:
        raise InputError(source, f"weights config does not build a network ({type(err).__name__}: {err})") from None
    if tensors is not None:
        for name, t in net.state_dict().items():
            if name in tensors and tuple(tensors[name].shape) != tuple(t.shape):
                raise InputError(
                    source,
                    f"weights do not fit the model: {name} has shape "
                    f"{tuple(tensors[name].shape)}, model wants {tuple(t.shape)}",
                )
    return net
