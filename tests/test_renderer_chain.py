"""The two-thread single chain (renderer.chain) and the local enhancer's fine skip."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch
from renderer_fixtures import dance  # noqa: E402

from generator.contract.weights import save_weights
from renderer.chain import SplitChain, run_chain
from renderer.labelmap import label_channels
from renderer.networks import RendererNetConfig, build_net, net_input
from renderer.posenorm import PoseStats
from renderer.render import KIND, Renderer, RendererConfig, to_uint8

TINY = dict(ngf=4, n_downsample=2, n_blocks=1, outer_kernel=3, max_channels=16, local_enhancer=True, ngf_local=4)
SIZE = 32


def _model(**kw) -> tuple[torch.nn.Module, RendererNetConfig]:
    torch.manual_seed(0)
    cfg = RendererNetConfig(**{**TINY, **kw})
    g = build_net(cfg).eval().requires_grad_(False)
    for p in g.parameters():  # random, visible weights: every part must be carried right
        with torch.no_grad():
            p.add_(0.05 * torch.randn_like(p))
    return g, cfg


def _plain(g, cfg, labels, smoothing=True):
    out, prev = [], None
    with torch.inference_mode():
        for lab in labels:
            frame = g(net_input(lab, prev, cfg)).clamp(-1, 1)
            out.append(frame)
            prev = frame if smoothing else None
    return out


def _labels(cfg, n=7):
    gen = torch.Generator().manual_seed(1)
    labs = [torch.rand(1, cfg.label_channels, SIZE, SIZE, generator=gen) * 2 - 1 for _ in range(n)]
    return [lab.contiguous(memory_format=torch.channels_last) for lab in labs]


@pytest.mark.parametrize(
    "kw",
    [
        dict(),
        dict(composite=True, background_size=SIZE),
        dict(
            label_channels=label_channels("fields"),
            texture_channels=2,
            texture_size=8,
            composite=True,
            background_size=SIZE,
            fine_skip=True,
        ),
        dict(input_rank=3, fine_skip=True),
        dict(
            label_channels=label_channels("fields") + 4,
            exemplar_channels=4,
            texture_channels=2,
            texture_size=8,
            composite=True,
            background_size=SIZE,
        ),  # the warped exemplar under the drawn dancer
        dict(
            label_channels=label_channels("fields") + 4,
            exemplar_channels=4,
            texture_channels=2,
            texture_size=8,
            composite=True,
            background_size=SIZE,
            face_window=0.25,
            ngf_face=4,
        ),  # + EDN's face enhancer
    ],
)
@pytest.mark.parametrize("smoothing", [True, False])
def test_split_chain_makes_the_plain_networks_frames(kw, smoothing):
    g, cfg = _model(**kw)
    labels = _labels(cfg)
    threads = torch.get_num_threads()
    got = list(run_chain(SplitChain(g, cfg), lambda t: labels[t], len(labels), smoothing, torch.inference_mode))
    assert torch.get_num_threads() == threads
    assert len(got) == len(labels)
    # Each frame is the plain network's step from the chain's own previous frame (over many
    # frames a random net amplifies rounding, so whole chains are compared on a trained one).
    with torch.inference_mode():
        for t, frame in enumerate(got):
            previous = got[t - 1] if smoothing and t else None
            want = g(net_input(labels[t], previous, cfg)).clamp(-1, 1)
            torch.testing.assert_close(frame, want, atol=2e-5, rtol=0)
    assert not torch.equal(got[-1], got[-2])


def test_split_chain_needs_a_temporal_local_enhancer():
    assert not SplitChain.supports(RendererNetConfig(local_enhancer=False))
    assert not SplitChain.pays_off(RendererNetConfig(local_enhancer=True))  # rgb: little to move off
    assert SplitChain.pays_off(RendererNetConfig(local_enhancer=True, label_channels=11, texture_channels=4))
    assert not SplitChain.pays_off(
        RendererNetConfig(local_enhancer=True, label_channels=11, texture_channels=4, input_rank=8)
    )  # folded back to full: slower
    g, cfg = _model(local_enhancer=False)
    with pytest.raises(ValueError, match="local-enhancer"):
        SplitChain(g, cfg)


def test_split_chain_raises_a_failure_in_the_caller_and_stops_when_left():
    g, cfg = _model()
    labels = _labels(cfg, 12)

    def label(t):
        if t == 6:
            raise RuntimeError("label 6 failed")
        return labels[t]

    before = threading.active_count()
    with pytest.raises(RuntimeError, match="label 6 failed"):
        list(run_chain(SplitChain(g, cfg), label, 12, True, torch.inference_mode))
    frames = run_chain(SplitChain(g, cfg), lambda t: labels[t], 12, True, torch.inference_mode)
    next(frames)
    frames.close()  # the reader goes away: both threads end
    assert threading.active_count() == before


def test_renderer_uses_the_split_chain_on_two_threads(tmp_path):
    rcfg = RendererConfig(
        RendererNetConfig(**TINY, label_channels=label_channels("fields")), size=SIZE, label_mode="fields"
    )
    g, _ = _model(label_channels=label_channels("fields"))
    path = tmp_path / "le.safetensors"
    save_weights(
        path,
        g.state_dict(),
        KIND,
        rcfg.to_dict(),
        extra={"dancer": {"pose_stats": PoseStats.of(dance(10, SIZE)).to_dict()}},
    )
    r = Renderer.from_pretrained(path, device="cpu", precision="fp32")
    r.tune()  # the measured memory layout first: the plain frames use it too
    seq = r.normalize_poses(dance(9, 128))
    labels = [r._label_at(seq, t) for t in range(len(seq))]
    plain = np.stack([to_uint8(f[0]) for f in _plain(r.net, r.config.net, labels)])
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = np.stack(list(r.render(seq, streams=1)))  # one thread: frame by frame
        assert r._chain is None
        torch.set_num_threads(2)
        split = np.stack(list(r.render(seq, streams=1)))  # split over two threads
        assert r._chain is not None
    finally:
        torch.set_num_threads(before)
    assert split.shape == one.shape == plain.shape == (9, SIZE, SIZE, 3)
    np.testing.assert_array_equal(one, plain)
    diff = np.abs(split.astype(int) - plain)  # the same frames up to rounding (a random net lets it grow)
    assert diff[:3].max() <= 1 and diff.mean() < 0.5


def test_fine_skip_is_carried_over_at_zero_and_then_trains(tmp_path):
    from train.renderer_training.surgery import NetChanges, load_init

    g, cfg = _model()
    rcfg = RendererConfig(cfg, size=SIZE, label_mode="rgb")
    path = tmp_path / "le.safetensors"
    save_weights(path, g.state_dict(), KIND, rcfg.to_dict())
    wide, wcfg = load_init(path, NetChanges(fine_skip=True))
    assert wcfg.net.fine_skip and wide.skip is not None
    x = net_input(_labels(cfg, 1)[0], None, cfg)
    with torch.no_grad():
        torch.testing.assert_close(wide.eval()(x), g(x))  # zero skip: the same function
    opt = torch.optim.Adam(wide.skip.parameters(), lr=1e-2)
    target = torch.zeros(1, 3, SIZE, SIZE)
    losses = []
    for _ in range(20):
        loss = (wide(x) - target).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0]  # the skip carries gradient
    with pytest.raises(ValueError, match="local enhancer"):
        build_net(RendererNetConfig(fine_skip=True))
