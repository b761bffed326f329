"""Renderer networks, pose normalization, weights loading and inference paths."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from renderer_fixtures import dance, standing_pose  # noqa: E402

from generator.contract.errors import InputError
from generator.contract.poses import PoseSequence
from generator.contract.skeleton import J, N_JOINTS
from generator.contract.weights import save_weights
from renderer.networks import RendererNetConfig, build_net, count_macs, net_input
from train.renderer_training.discriminators import DiscriminatorConfig, MultiscaleDiscriminator
from renderer.posenorm import PoseNormalizer, PoseStats
from renderer import autotune
from renderer.render import KIND, Renderer, RendererConfig, precision_candidates

pytestmark = pytest.mark.usefixtures("one_thread")


TINY = dict(ngf=4, n_downsample=2, n_blocks=1, outer_kernel=3, max_channels=16)


@pytest.mark.parametrize("size", [32, 48, 64])
@pytest.mark.parametrize("upsample", ["transpose", "resize"])
def test_generator_shapes(size, upsample):
    cfg = RendererNetConfig(**TINY, upsample=upsample)
    g = build_net(cfg)
    x = net_input(torch.randn(2, 3, size, size), None, cfg)
    assert x.shape == (2, 6, size, size)
    y = g(x)
    assert y.shape == (2, 3, size, size)
    assert y.abs().max() <= 1.0


def test_fields_label_holds_exact_part_distances_and_the_body_frame():
    from renderer.labelmap import BODY_FRAME_SPAN, BODY_PARTS, FIELD_REACH, label_channels, label_map

    kp = np.zeros((N_JOINTS, 2), np.float32)
    cf = np.zeros(N_JOINTS, np.float32)
    kp[J["neck"]], kp[J["mid_hip"]] = (20.3, 10.0), (20.3, 40.0)  # only the spine is known
    cf[[J["neck"], J["mid_hip"]]] = 1
    lab = label_map(kp, cf, (64, 48), "fields")
    assert lab.shape == (label_channels("fields"), 48, 64)
    ramps, frame = (lab[3 : 3 + len(BODY_PARTS)] + 1) / 2, lab[3 + len(BODY_PARTS) :]
    torso = list(BODY_PARTS).index("torso")
    reach = FIELD_REACH * 48
    assert ramps[torso, 25, 25] == pytest.approx(1 - 4.7 / reach, abs=1e-5)  # 4.7 px beside the bone
    assert ramps[torso, 43, 20] == pytest.approx(1 - np.hypot(0.3, 3) / reach, abs=1e-5)  # past its end
    assert ramps[torso, 0, 63] == 0
    assert np.all(np.delete(ramps, torso, 0) == 0)  # no other part is known
    spine = 30.0 * BODY_FRAME_SPAN
    assert frame[1, 25, 20] == pytest.approx(15 / spine, abs=1e-5)  # along: neck -> hip
    assert abs(frame[0, 25, 30]) == pytest.approx(9.7 / spine, abs=1e-5)  # across the spine
    assert np.sign(frame[0, 25, 30]) == -np.sign(frame[0, 25, 10])  # the two sides differ
    cf[J["mid_hip"]] = 0
    assert np.all(label_map(kp, cf, (64, 48), "fields")[3 + len(BODY_PARTS) :] == 0)  # no spine, no frame


def test_local_enhancer_and_limb_labels():
    cfg = RendererNetConfig(**TINY, local_enhancer=True, label_channels=20, temporal=False)
    y = build_net(cfg)(torch.randn(1, 20, 64, 64))
    assert y.shape == (1, 3, 64, 64)


@pytest.mark.parametrize("size", [32, 64])
def test_multiscale_discriminator_features(size):
    d = MultiscaleDiscriminator(DiscriminatorConfig(input_channels=12, ndf=4, n_layers=3, num_d=2))
    out = d(torch.randn(2, 12, size, size))
    assert len(out) == 2 and all(len(feats) == 5 for feats in out)
    assert out[0][-1].shape[1] == 1 and out[0][-1].shape[-1] > out[1][-1].shape[-1]


def test_mac_count_matches_hand_count():
    cfg = RendererNetConfig(ngf=8, n_downsample=1, n_blocks=0, outer_kernel=3, max_channels=64)
    macs = count_macs(build_net(cfg), torch.zeros(1, 6, 16, 16))
    hand = 16 * 16 * 6 * 8 * 9 + 8 * 8 * 8 * 16 * 9 + 8 * 8 * 16 * 8 * 9 + 16 * 16 * 8 * 3 * 9
    assert macs == hand


# --- pose normalization ---------------------------------------------------------------------


def _standing(n, height, feet_ys, centre_x, size=256):
    kp = np.stack([standing_pose(height, y, centre_x) for y in np.resize(feet_ys, n)])
    return PoseSequence(kp, np.ones((n, N_JOINTS), np.float32), 30.0, (size, size))


def test_tall_far_dancer_maps_onto_short_target():
    source = _standing(40, 150.0, [150.0], 100.0)  # tall, but standing far back (feet high)
    target = _standing(40, 90.0, [235.0], 128.0)  # short, near the camera
    out = PoseNormalizer.fit(source, target).apply(source)
    feet = out.keypoints[:, [J["r_ankle"], J["l_ankle"], J["r_big_toe"], J["l_big_toe"]], 1].max(1)
    height = feet - out.keypoints[:, J["nose"], 1]
    target_height = 235.0 - target.keypoints[0, J["nose"], 1]
    np.testing.assert_allclose(feet, 235.0, atol=0.5)
    np.testing.assert_allclose(height, target_height, rtol=0.01)
    assert out.size == target.size


def test_depth_range_interpolates_between_near_and_far():
    # The source walks from far (feet at 120, small) to near (feet at 200, big); so does the target.
    n = 60
    ys = np.linspace(120, 200, n)
    src_kp = np.stack([standing_pose(60 + (y - 120) * 0.75, y, 128) for y in ys])
    source = PoseSequence(src_kp, np.ones((n, N_JOINTS), np.float32), 30.0, (256, 256))
    tys = np.linspace(150, 240, n)
    tgt_kp = np.stack([standing_pose(40 + (y - 150) * 0.5, y, 100) for y in tys])
    target = PoseSequence(tgt_kp, np.ones((n, N_JOINTS), np.float32), 30.0, (256, 256))
    norm = PoseNormalizer.fit(source, target)
    out = norm.apply(source).keypoints
    s, t = norm.source, norm.target
    feet = out[:, J["r_big_toe"], 1]
    alpha = (ys - s.far_y) / (s.near_y - s.far_y)
    np.testing.assert_allclose(feet, t.far_y + alpha * (t.near_y - t.far_y), atol=0.5)
    assert feet[0] < feet[-1]
    mid = n // 2  # half way, the height is half way between the target's far and near heights
    h = feet[mid] - out[mid, J["nose"], 1]
    assert t.far_height < h < t.near_height


def test_pose_stats_roundtrip_and_missing_feet():
    seq = dance(20, 128)
    stats = PoseStats.of(seq)
    assert PoseStats.from_dict(stats.to_dict()) == stats
    broken = seq.replace(confidence=seq.confidence.copy())
    broken.confidence[:, :] = 0
    with pytest.raises(ValueError, match="feet and head"):
        PoseStats.of(broken)


# --- weights, inference ---------------------------------------------------------------------


def _weights(tmp_path, temporal=True) -> Path:
    cfg = RendererConfig(RendererNetConfig(**TINY, temporal=temporal), size=32, label_mode="rgb")
    g = build_net(cfg.net)
    path = tmp_path / "r.safetensors"
    save_weights(
        path,
        g.state_dict(),
        KIND,
        cfg.to_dict(),
        extra={"dancer": {"pose_stats": PoseStats.of(dance(10, 32)).to_dict()}},
        dtype=torch.float16,
    )
    return path


def test_render_streams_frames(tmp_path):
    r = Renderer.from_pretrained(_weights(tmp_path), device="cpu", precision="fp32")
    seq = r.normalize_poses(dance(6, 128))
    assert seq.size == (32, 32)
    frames = r.render(seq)
    first = next(frames)
    assert first.shape == (32, 32, 3) and first.dtype == np.uint8
    assert torch.is_grad_enabled() and not torch.is_inference_mode_enabled()  # nothing leaks between frames
    assert len(list(frames)) == 5
    smooth = list(r.render(seq))
    blank = list(r.render(seq, smoothing=False))
    assert not np.array_equal(smooth[3], blank[3])  # the previous frame matters
    np.testing.assert_array_equal(smooth[0], blank[0])


def test_parallel_streams_match_one_chain():
    # The shipped dancer: a trained chain forgets a blank start within frames (a random net need not).
    r = Renderer.from_pretrained(device="cpu", precision="fp32")
    seq = r.normalize_poses(dance(37, 128))
    one = np.stack(list(r.render(seq, streams=1))).astype(np.float64)
    threads = torch.get_num_threads()
    frames = r.render(seq, streams=2, chunk=8, warmup=3)
    two = [next(frames)]
    assert torch.is_grad_enabled() and not torch.is_inference_mode_enabled()
    two = np.stack(two + list(frames)).astype(np.float64)
    assert torch.get_num_threads() == threads  # restored after the workers
    assert two.shape == one.shape  # every frame, in order
    np.testing.assert_allclose(two[:8], one[:8], atol=1)  # the first chunk is the same chain
    err = ((two - one) ** 2).mean(axis=(1, 2, 3))
    assert 10 * np.log10(255**2 / max(err.max(), 1e-12)) > 45  # chunk starts settle within 3 frames
    # Three streams, seven equal chunks: each frame must be the one chain's frame of the same
    # index (the dance moves: a chunk five frames away is far from it, so a swap shows).
    three = np.stack(list(r.render(seq.slice(0, 35), streams=3, chunk=5, warmup=3))).astype(np.float64)
    assert len(three) == 35
    err3 = ((three - one[:35]) ** 2).mean(axis=(1, 2, 3))
    assert 10 * np.log10(255**2 / max(err3.max(), 1e-12)) > 45
    apart = ((one[5:35] - one[:30]) ** 2).mean(axis=(1, 2, 3))
    assert 10 * np.log10(255**2 / apart.min()) < 40


def test_a_failing_stream_raises_in_the_caller(tmp_path):
    r = Renderer.from_pretrained(_weights(tmp_path), device="cpu", precision="fp32")
    seq = r.normalize_poses(dance(30, 128))
    bad = r.label

    def label(kp, cf, size):
        if kp[0, 0] == seq.keypoints[20, 0, 0]:
            raise RuntimeError("label failed")
        return bad(kp, cf, size)

    r.label = label
    with pytest.raises(RuntimeError, match="label failed"):
        list(r.render(seq, streams=2, chunk=8))


def test_corrupt_weights_file_is_a_clear_error(tmp_path):
    path = _weights(tmp_path)
    data = path.read_bytes()
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="bad.safetensors"):
        Renderer.from_pretrained(bad)
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not weights at all")
    with pytest.raises(InputError, match="junk.safetensors"):
        Renderer.from_pretrained(junk)
    with pytest.raises(InputError, match="not found"):
        Renderer.from_pretrained(tmp_path / "missing.safetensors")
    other = tmp_path / "gen.safetensors"
    save_weights(other, {"w": torch.zeros(2)}, "generator", {})
    with pytest.raises(InputError, match="expected a 'renderer'"):
        Renderer.from_pretrained(other)


def test_precision_auto_is_measured_and_cached(tmp_path, monkeypatch):
    cpu = torch.device("cpu")
    assert precision_candidates("auto", cpu) == ("fp32", "bf16")  # left to measurement
    assert precision_candidates("fp32", cpu) == ("fp32",) and precision_candidates("fp16", cpu) == ("bf16",)
    with pytest.raises(InputError):
        precision_candidates("int8", cpu)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    path = _weights(tmp_path)
    r = Renderer.from_pretrained(path, "cpu", "auto")
    plan = r.tune()
    assert plan.source == "measured"
    kinds = {k: v for k, v in plan.fps.items() if k.split()[0] in ("fp32", "bf16")}
    assert len(kinds) == 4 and kinds[f"{plan.precision} {plan.layout}"] == max(kinds.values())
    assert r.precision == plan.precision
    again = Renderer.from_pretrained(path, "cpu", "auto").tune()
    assert again.source == "cache" and again.to_dict() == plan.to_dict()
    assert Renderer.from_pretrained(path, "cpu", "fp32").tune().source == "measured"  # its own entry
    # Only the measurement decides: make bf16 NCHW the fastest and it is chosen.
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "other"))
    picks = {}
    original = Renderer._configure

    def configure(self, precision, channels_last):
        picks["now"] = (precision, channels_last)
        original(self, precision, channels_last)

    monkeypatch.setattr(Renderer, "_configure", configure)
    speeds = {("fp32", True): 10.0, ("fp32", False): 11.0, ("bf16", True): 9.0, ("bf16", False): 12.0}
    monkeypatch.setattr(
        autotune,
        "time_chain",
        lambda run, fastest=True: (list(run()), speeds.get(picks["now"], 1.0) if fastest else 5.0)[1],
    )
    r = Renderer.from_pretrained(path, "cpu", "auto")
    plan = r.tune()
    assert (plan.precision, plan.channels_last) == ("bf16", False)
    assert r.dtype == torch.bfloat16 and r.memory_format == torch.contiguous_format
    conv = next(m for m in r.net.modules() if isinstance(m, torch.nn.Conv2d))
    assert conv.weight.is_contiguous() and not conv.weight.is_contiguous(memory_format=torch.channels_last)


def test_autotune_cache_survives_unwritable_and_damaged_files(tmp_path, monkeypatch):
    path = _weights(tmp_path)
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("x")
    monkeypatch.setenv("XDG_CACHE_HOME", str(blocker))  # the cache folder cannot be made
    seq = dance(4, 32)
    assert len(list(Renderer.from_pretrained(path, "cpu", "auto").render(seq))) == 4
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "c"))
    cache = autotune.cache_file()
    cache.parent.mkdir(parents=True)
    for junk in ("{not json", '{"version": 1, "plans": {"k": 5}}', "[]"):
        cache.write_text(junk)
        assert Renderer.from_pretrained(path, "cpu", "auto").tune().source == "measured"
    assert Renderer.from_pretrained(path, "cpu", "auto").tune().source == "cache"  # rewritten whole
    data = __import__("json").loads(cache.read_text())
    key = next(iter(data["plans"]))
    data["plans"][key]["streams"] = -3  # a damaged entry is measured again
    cache.write_text(__import__("json").dumps(data))
    assert Renderer.from_pretrained(path, "cpu", "auto").tune().source == "measured"


def test_short_dance_is_shared_between_streams_on_one_thread_each(tmp_path):
    import threading

    r = Renderer.from_pretrained(_weights(tmp_path), device="cpu", precision="fp32")
    seen = []
    label = r.label

    def spy(kp, cf, size):
        seen.append((threading.current_thread().name, torch.get_num_threads()))
        return label(kp, cf, size)

    r.label = spy
    seq = dance(64, 32)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        one = np.stack(list(r.render(seq, streams=1)))
        r.plan = autotune.Plan("fp32", True, chain_threads=1, streams=2)
        seen.clear()
        two = np.stack(list(r.render(seq)))  # 64 frames: two chunks of 32
        assert {name for name, _ in seen} == {"render-0", "render-1"} and {n for _, n in seen} == {1}
        assert len(seen) == 64 + 3  # the second chunk's warm-up frames
        np.testing.assert_array_equal(two[:32], one[:32])
        seen.clear()
        list(r.render(seq.slice(0, 40)))  # too short for two 30-frame chunks each
        names = [name for name, _ in seen]
        assert (names.count("render-0"), names.count("render-1")) == (30, 10 + 3)
        r.plan = autotune.Plan("fp32", True, chain_threads=1, streams=1)
        seen.clear()
        list(r.render(seq))  # a lone chain on one intra-op thread
        assert {n for _, n in seen} == {1} and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_bf16_matches_fp32(tmp_path):
    path = _weights(tmp_path)
    seq = dance(4, 32)
    a = np.stack(list(Renderer.from_pretrained(path, "cpu", "fp32").render(seq))).astype(np.float64)
    b = np.stack(list(Renderer.from_pretrained(path, "cpu", "bf16").render(seq))).astype(np.float64)
    psnr = 10 * np.log10(255**2 / max(((a - b) ** 2).mean(), 1e-10))
    assert psnr > 30


def test_composite_draws_the_dancer_over_the_plate():
    from renderer.networks import CompositeGenerator

    cfg = RendererNetConfig(**TINY, composite=True, background_size=32)
    g = build_net(cfg)
    assert isinstance(g, CompositeGenerator)
    with torch.no_grad():
        g.background.uniform_(-1, 1)
        out_conv = g.net.out[0]
        out_conv.weight.zero_()
        out_conv.bias.copy_(torch.tensor([0.5, -0.2, 0.1, -30.0]))  # alpha 0: only the room
        x = net_input(torch.randn(1, 3, 32, 32), None, cfg)
        torch.testing.assert_close(g(x), g.background)
        out_conv.bias[3] = 30.0  # alpha 1: only the dancer
        torch.testing.assert_close(
            g(x), torch.tanh(torch.tensor([0.5, -0.2, 0.1])).view(1, 3, 1, 1).expand(1, 3, 32, 32)
        )
        half = g(net_input(torch.randn(1, 3, 16, 16), None, cfg))  # coarse-to-fine: the plate follows
        assert half.shape == (1, 3, 16, 16)
    assert "background" in g.state_dict()  # saved with the weights


def test_body_texture_is_read_at_the_body_frame_coordinates():
    from renderer.labelmap import label_channels
    from renderer.networks import BodyTexture

    cfg = RendererNetConfig(**TINY, label_channels=label_channels("fields"), texture_channels=1, texture_size=4)
    tex = BodyTexture(torch.nn.Identity(), cfg)  # the identity shows what the network is handed
    with torch.no_grad():
        tex.texture.copy_(torch.arange(16.0).view(1, 1, 4, 4))  # row = along the spine, column = across
    x = torch.zeros(1, cfg.input_channels, 2, 2)
    lc = cfg.label_channels
    x[0, lc - 2] = torch.tensor([[-0.75, 0.75], [-0.75, 0.75]])  # across: texel columns 0 and 3
    x[0, lc - 1] = torch.tensor([[-0.75, -0.75], [0.25, 0.25]])  # along: texel rows 0 and 2
    out = tex(x)
    assert out.shape == (1, cfg.network_inputs, 2, 2)
    torch.testing.assert_close(out[0, -1], torch.tensor([[0.0, 3.0], [8.0, 11.0]]))
    torch.testing.assert_close(out[:, :-1], x)
    with pytest.raises(ValueError, match="fields"):
        build_net(RendererNetConfig(**TINY, texture_channels=1))


def test_shipped_dancers_load_by_name():
    best, fast = Renderer.from_pretrained("default"), Renderer.from_pretrained("fast")
    assert best.config.label_mode == "fields" and best.config.net.composite
    assert fast.config.label_mode == "rgb" and not fast.config.net.composite
    assert Renderer.from_pretrained().source == best.source
    with pytest.raises(InputError, match="nope"):
        Renderer.from_pretrained("nope.safetensors")


@pytest.mark.parametrize("shape", [(2, 8, 64, 64), (1, 16, 8, 8)])  # group-norm and var_mean paths
def test_instance_norm_keeps_channels_last_and_stays_exact(shape):
    from renderer.networks import InstanceNorm

    torch.manual_seed(0)
    # A channel whose mean dwarfs its spread: group norm's channels_last kernel loses it.
    x = (5 + 0.01 * torch.randn(*shape, dtype=torch.float64)).contiguous(memory_format=torch.channels_last)
    want = torch.nn.functional.instance_norm(x)
    xf = x.float().requires_grad_(True)
    got = InstanceNorm()(xf)
    assert got.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(got.double(), want, atol=2e-4, rtol=0)
    weights = torch.randn(shape, dtype=torch.float64)
    (got * weights.float()).sum().backward()
    xd = x.clone().requires_grad_(True)
    (torch.nn.functional.instance_norm(xd) * weights).sum().backward()
    torch.testing.assert_close(xf.grad.double(), xd.grad, atol=0.5, rtol=2e-2)  # grads ~ 1/std = 100
    nchw = InstanceNorm()(x.float().contiguous())
    torch.testing.assert_close(nchw.double(), want, atol=2e-4, rtol=0)


def test_the_face_enhancer_draws_on_a_window_at_the_head_and_nowhere_else():
    from renderer.labelmap import label_map
    from renderer.networks import net_input

    size = 64
    poses = dance(1, size)
    kp, cf = poses.keypoints[0], poses.confidence[0]
    lab = torch.from_numpy(label_map(kp, cf, (size, size), "fields"))[None]
    cfg = RendererNetConfig(
        label_channels=lab.shape[1],
        composite=True,
        background_size=size,
        face_window=0.25,
        ngf=4,
        n_downsample=2,
        n_blocks=1,
        max_channels=16,
        ngf_face=4,
    )
    torch.manual_seed(0)
    g = build_net(cfg).eval()
    x = net_input(lab, None, cfg)
    corners, seen = g.face.boxes(lab)
    win = g.face.window(size)
    centre = corners[0].float().numpy() + win / 2
    nose, neck = kp[J["nose"]], kp[J["neck"]]
    assert bool(seen[0]) and win == 16
    assert abs(centre[0] - nose[0]) <= 2 and nose[1] - 2 <= centre[1] <= neck[1]  # on the head's bones
    with torch.no_grad():
        drawn = g(x)
        face, g.face = g.face, None
        torch.testing.assert_close(drawn, g(x).clamp(-1, 1))  # a new enhancer changes nothing
        g.face = face
        face.net[-1].bias.fill_(0.5)
        moved = (g(x) - drawn).abs().amax(1)[0]
        headless = cf.copy()
        headless[[J["nose"], J["r_ear"], J["l_ear"]]] = 0
        lab2 = torch.from_numpy(label_map(kp, headless, (size, size), "fields"))[None]
        x2 = net_input(lab2, None, cfg)
        g.face = None
        plain2 = g(x2).clamp(-1, 1)
        g.face = face
        torch.testing.assert_close(g(x2), plain2)  # no head seen: no window
    x0, y0 = corners[0].tolist()
    inside = torch.zeros(size, size, dtype=torch.bool)
    inside[y0 : y0 + win, x0 : x0 + win] = True
    assert moved[~inside].max() == 0 and moved[inside].max() > 0.2
    with pytest.raises(ValueError, match="face enhancer needs"):
        build_net(RendererNetConfig(face_window=0.2))  # rgb labels have no head ramp
