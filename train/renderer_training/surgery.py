"""Weight surgery on a trained renderer network: load one to fine-tune, change its architecture
with its weights carried over (richer labels, a body texture, a composite output, a fine skip,
pix2pixHD's local enhancer, factorised input convs), and freeze parts of it."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import torch

from generator.contract.errors import InputError
from generator.contract.weights import load_into, load_weights
from renderer.exemplar import EXEMPLAR_CHANNELS, split_bank
from renderer.labelmap import label_channels
from renderer.networks import RendererNetConfig, ResnetBlock, build_net, core_prefix, net_core, texture_key
from renderer.render import KIND, RendererConfig


def parameter_groups(gen: torch.nn.Module) -> dict[str, list[str]]:
    """Names of the generator's parameters by part: encoder, bottleneck, decoder."""
    from renderer.networks import net_core

    net, prefix = net_core(gen)
    core = getattr(net, "global_net", net)
    prefix += "global_net." if core is not net else ""
    groups = {"encoder": [], "bottleneck": [], "decoder": []}
    seen_block = False
    for i, mod in enumerate(core.head):
        part = "bottleneck" if isinstance(mod, ResnetBlock) else ("decoder" if seen_block else "encoder")
        seen_block |= isinstance(mod, ResnetBlock)
        groups[part] += [f"{prefix}head.{i}.{n}" for n, _ in mod.named_parameters()]
    groups["decoder"] += [f"{prefix}out.{n}" for n, _ in core.out.named_parameters()]
    return groups


def freeze(gen: torch.nn.Module, names: tuple[str, ...]) -> int:
    """Freeze groups or parameter-name prefixes; returns how many tensors were frozen."""
    groups = parameter_groups(gen)
    chosen = set()
    for name in names:
        if name in groups:
            chosen |= set(groups[name])
        else:
            hits = {n for n, _ in gen.named_parameters() if n.startswith(name)}
            if not hits:
                raise InputError(
                    None, f"--freeze {name!r} matches no generator parameter (groups: {', '.join(groups)})"
                )
            chosen |= hits
    for n, p in gen.named_parameters():
        if n in chosen:
            p.requires_grad_(False)
    return len(chosen)


@dataclass
class NetChanges:
    """Architecture options given for a run. None keeps the init file's (from scratch: the
    config's); with an init file, a change carries its weights over to the new architecture."""

    label_mode: str | None = None  # richer labels: "rgb" -> "limbs" / "fields"
    composite: bool | None = None  # draw the dancer over a learned plate of the room
    texture_channels: int | None = None  # a learned texture in the body frame
    input_rank: int | None = None  # factorise the input convs (truncated SVD)
    fine_skip: bool | None = None  # local enhancer: 1x1 skip to its output conv
    grow: bool = False  # wrap a global generator in pix2pixHD's local enhancer
    exemplars: bool | None = None  # labels also carry a bank frame warped onto the pose
    face_window: float | None = None  # EDN's face enhancer on this share of the side (0: none)

    def apply(self, net: RendererNetConfig) -> RendererNetConfig:
        """A copy of ``net`` with the options given here (label channels follow the label mode
        and the exemplar channels, which come last)."""
        net = replace(net)
        for name in ("composite", "texture_channels", "input_rank", "fine_skip", "face_window"):
            if getattr(self, name) is not None:
                setattr(net, name, getattr(self, name))
        figure = label_channels(self.label_mode) if self.label_mode is not None else net.figure_channels
        if self.exemplars is not None:
            net.exemplar_channels = EXEMPLAR_CHANNELS if self.exemplars else 0
        net.label_channels = figure + net.exemplar_channels
        return net


def load_init(path: str | Path, changes: NetChanges | None = None) -> tuple[torch.nn.Module, RendererConfig]:
    """The network of a renderer weights file, with ``changes`` made: ``grow`` wraps a global
    generator in a new local enhancer (pix2pixHD's coarse-to-fine step: the global net was
    trained at half size); a label mode, composite, texture or fine skip other than the file's
    gives the new architecture with the file's weights carried over (see ``carry_over``); an
    input rank factorises its input convs (see ``factorize_input_convs``)."""
    changes = changes or NetChanges()
    if changes.input_rank is not None:
        full, rcfg = load_init(path, replace(changes, input_rank=None))
        if changes.input_rank == rcfg.net.input_rank:
            return full, rcfg
        if rcfg.net.input_rank:
            raise InputError(path, "its input convs are factorised already")
        rcfg.net.input_rank = changes.input_rank
        net = build_net(rcfg.net)
        factorize_input_convs(full, net)
        return net, rcfg
    tensors, config, _ = load_weights(path, KIND)
    tensors, _ = split_bank(tensors)  # a fine-tune chooses its own dancer's exemplars
    try:
        rcfg = RendererConfig.from_dict(config)
    except (KeyError, TypeError, ValueError) as err:
        raise InputError(path, f"renderer config is damaged ({err})") from None
    old = replace(rcfg.net)
    if changes.grow and not rcfg.net.local_enhancer:
        rcfg.net.local_enhancer = True
        net = build_net(rcfg.net)
        load_into(net_core(net)[0].global_net, tensors, path)
        return net, rcfg
    if changes.label_mode is not None and changes.label_mode != rcfg.label_mode:
        rcfg.label_mode = changes.label_mode
    else:
        changes = replace(changes, label_mode=None)
    rcfg.net = changes.apply(rcfg.net)
    if changes.composite is not None:
        rcfg.net.background_size = rcfg.size
    try:
        net = build_net(rcfg.net)
    except ValueError as err:
        raise InputError(path, str(err)) from None
    if rcfg.net == old:
        load_into(net, tensors, path)
    else:
        carry_over(tensors, old, net, rcfg.net, path)
    return net, rcfg


def factorize_input_convs(full: torch.nn.Module, low: torch.nn.Module) -> None:
    """Copy ``full`` into ``low``, whose input KxK convs are a 1x1 conv to rank r then a KxK
    conv: the truncated SVD of each weight (C_out*K*K x C_in) gives the closest such pair (the
    1x1 conv commutes with the padding, so at full rank the network is unchanged)."""
    src = full.state_dict()
    own = low.state_dict()
    with torch.no_grad():
        for name, dst in own.items():
            if name in src:
                dst.copy_(src[name])
        for name, mod in low.named_modules():
            if not (
                isinstance(mod, torch.nn.Sequential)
                and len(mod) == 2
                and isinstance(mod[0], torch.nn.Conv2d)
                and mod[0].kernel_size == (1, 1)
                and f"{name}.weight" in src
            ):
                continue
            w = src[f"{name}.weight"].float()  # (out, in, k, k)
            out_c, in_c, kh, kw = w.shape
            u, sv, vt = torch.linalg.svd(w.permute(0, 2, 3, 1).reshape(-1, in_c), full_matrices=False)
            r = mod[0].out_channels
            own[f"{name}.0.weight"].copy_(vt[:r].reshape(r, in_c, 1, 1))
            own[f"{name}.1.weight"].copy_((u[:, :r] * sv[:r]).reshape(out_c, kh, kw, r).permute(0, 3, 1, 2))
            own[f"{name}.1.bias"].copy_(src[f"{name}.bias"])
    low.load_state_dict(own)


ALPHA_BIAS = 2.0  # a carried-over network starts opaque (alpha 0.98): it still draws the whole frame


def carry_over(
    tensors: dict[str, torch.Tensor], old: RendererNetConfig, gen: torch.nn.Module, new: RendererNetConfig, path
) -> None:
    """Load a generator's weights into one with more label channels, a body texture and/or a
    composite output.

    The input convs keep their weights on the old label channels (the stick figure comes
    first in every richer mode), on the previous frame and on the old texture channels; new
    input channels start at zero, so the network computes what it did until training makes
    use of them. A new alpha output starts at zero weight and bias ``ALPHA_BIAS``; a new fine
    skip at zero. Anything else must match."""
    if (
        old.label_channels > new.label_channels
        or old.texture_channels not in (0, new.texture_channels)
        or old.exemplar_channels > new.exemplar_channels
        or (old.exemplar_channels and old.figure_channels != new.figure_channels)
        or (old.composite and not new.composite)
        or (old.fine_skip and not new.fine_skip)
        or old.face_window
    ):
        raise InputError(
            path,
            "can only add label channels, exemplars, texture, a composite output, a fine skip "
            "or a face enhancer to a trained renderer (one without a face enhancer)",
        )
    prefix, old_prefix = core_prefix(new), core_prefix(old)
    own = gen.state_dict()
    src = {prefix + k[len(old_prefix) :]: v for k, v in tensors.items() if k.startswith(old_prefix)}
    wrappers = {"background": "background", texture_key(new): texture_key(old)}  # their own tensors
    for name, old_name in wrappers.items():
        if old_name in tensors and name in own:
            src[name] = tensors[old_name]
    skip = {k for k in own if k.startswith(prefix + "skip.")} if new.fine_skip and not old.fine_skip else set()
    fresh = {k for k in own if k.startswith("face.")} if new.face_window and not old.face_window else set()
    missing = sorted(k for k in own if k not in src and k not in wrappers and k not in skip | fresh)
    if missing:
        raise InputError(path, f"weights do not fit the model: missing {missing[:3]}")
    lo, ln, prev = old.label_channels, new.label_channels, old.output_channels
    with torch.no_grad():
        for name, dst in own.items():
            if name in skip:
                dst.zero_()
            if name not in src:
                continue
            t = src[name].to(dst.dtype)
            if t.shape == dst.shape:
                dst.copy_(t)
            elif t.dim() == 4 and t.shape[0] == dst.shape[0]:  # an input conv: new input channels
                dst.zero_()
                dst[:, :lo] = t[:, :lo]
                dst[:, ln : ln + prev] = t[:, lo : lo + prev]
                dst[:, ln + prev : ln + prev + old.texture_channels] = t[:, lo + prev :]
            elif t.shape[1:] == dst.shape[1:] and t.shape[0] + 1 == dst.shape[0]:  # output conv: + alpha
                dst.zero_()
                dst[:-1] = t
                if t.dim() == 1:
                    dst[-1] = ALPHA_BIAS
            else:
                raise InputError(
                    path,
                    f"weights do not fit the model: {name} has shape {tuple(t.shape)}, model wants {tuple(dst.shape)}",
                )
    gen.load_state_dict(own)
