"""The music-to-dance model: it learns, its style producer separates styles, and inference
handles any length and every style form with bounded seams."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from generator.contract.errors import InputError
from generator.model import DanceModel, GeneratorConfig, contrastive_loss, kinetic_log_l1
from generator.contract.skeleton import J
from generator.music import FeatureStats
from generator.sampling import DanceGenerator, save_generator
from tests.tiny import SMALL_GENERATOR


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Tiny models run fastest on one thread (and do not fight other work for the cores)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


SMALL = dict(SMALL_GENERATOR, window=60)


def toy_dance(music: np.ndarray, style: int, rng) -> np.ndarray:
    """A (T, 42) dance driven by the music: style 0 swings slowly, style 1 jitters fast."""
    T = len(music)
    t = np.arange(T)[:, None]
    base = rng.normal(0, 0.15, (1, 42))
    if style == 0:
        motion = 0.08 * np.sin(t / 6.0 + np.arange(42)) * (1 + music[:, :1])
    else:
        motion = 0.03 * np.sign(np.sin(t * 1.7 + np.arange(42))) * (1 + music[:, 1:2])
    return (base + motion).astype(np.float32)


def toy_batch(n, T, seed=0):
    rng = np.random.default_rng(seed)
    music = rng.normal(0, 1, (n, T, 36)).astype(np.float32)
    styles = np.arange(n) % 2
    dance = np.stack([toy_dance(m, s, rng) for m, s in zip(music, styles)])
    return torch.from_numpy(music), torch.from_numpy(dance), torch.from_numpy(styles)


def test_model_overfits_a_tiny_set():
    torch.manual_seed(0)
    model = DanceModel(GeneratorConfig(**SMALL))
    music, dance, styles = toy_batch(4, 40)
    mask = torch.ones(4, 40, 21)
    opt = torch.optim.AdamW(model.parameters(), 3e-3)
    first = None
    for _ in range(200):
        out = model(music, dance, mask, dance, styles)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        first = first if first is not None else out["rcon"].item()
    assert out["rcon"].item() < first / 10


def centroid_accuracy(emb: np.ndarray, labels: np.ndarray) -> float:
    cents = np.stack([emb[labels == k].mean(0) for k in np.unique(labels)])
    pred = np.argmin(((emb[:, None] - cents[None]) ** 2).sum(-1), axis=1)
    return float((pred == labels).mean())


def test_kinetic_loss_judges_the_whole_body_speed_curve():
    T = 30
    stops = np.where(np.arange(T) % 10 == 0, 0.0, 0.02)  # the body stops every 10 frames
    true = torch.from_numpy(np.repeat(stops[:, None], 21, 1)).float()[None]
    mask = torch.ones(1, T, 21)
    # the same body speed carried by other joints: 11 of them faster, the other 10 still
    other_joints = true.clone()
    other_joints[..., ::2] *= 21 / 11
    other_joints[..., 1::2] = 0
    never_stops = torch.full_like(true, float(stops.mean()))  # the mean speed, no stops
    loss = lambda s: float(kinetic_log_l1(s, true, mask, 0.002))  # noqa: E731
    assert loss(true) == 0 and loss(other_joints) < 1e-6
    assert loss(never_stops) > 0.3
    assert float(kinetic_log_l1(never_stops, true, torch.zeros(1, T, 21), 0.002)) == 0  # nothing present


def test_style_producer_separates_two_styles():
    torch.manual_seed(1)
    model = DanceModel(GeneratorConfig(**SMALL))
    producer = model.style_producer
    opt = torch.optim.AdamW(producer.parameters(), 3e-3)
    for step in range(60):
        _, dance, styles = toy_batch(8, 40, seed=step)
        c_s, _ = producer(dance)
        loss = contrastive_loss(c_s, styles, margin=1.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
    producer.eval()
    _, dance, styles = toy_batch(20, 40, seed=999)  # unseen clips
    with torch.no_grad():
        emb = producer(dance)[0].numpy()
    assert centroid_accuracy(emb, styles.numpy()) >= 0.95
    dist_same = np.linalg.norm(emb[0] - emb[2])
    dist_diff = np.linalg.norm(emb[0] - emb[1])
    assert dist_diff > dist_same


@pytest.fixture(scope="module")
def generator(tmp_path_factory):
    torch.manual_seed(2)
    cfg = GeneratorConfig(**SMALL)
    model = DanceModel(cfg)
    music, dance, styles = toy_batch(4, 60)
    opt = torch.optim.AdamW(model.parameters(), 3e-3)
    for _ in range(40):  # a little training so that poses follow the initial pose
        out = model(music, dance, torch.ones(4, 60, 21), dance, styles)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
    stats = FeatureStats(np.zeros(36, np.float32), np.ones(36, np.float32))
    means = np.random.default_rng(0).normal(0, 0.5, (3, cfg.d_model)).astype(np.float32)
    path = tmp_path_factory.mktemp("gen") / "generator.safetensors"
    save_generator(path, model.eval(), stats, ["popping", "locking", "anime"], means, dtype=torch.float16)
    return DanceGenerator.from_pretrained(path), model, path


def test_weights_round_trip(generator):
    gen, model, path = generator
    assert gen.styles == ["popping", "locking", "anime"]
    loaded = gen.model.state_dict()
    for k, v in model.state_dict().items():
        if v.is_floating_point():
            torch.testing.assert_close(loaded[k], v.half().float())
    assert path.stat().st_size < 10e6


def test_generate_one_second_and_every_style_form(generator, tmp_path):
    gen, _, _ = generator
    feats = np.random.default_rng(3).normal(0, 1, (30, 36)).astype(np.float32)
    ref = gen.generate(np.random.default_rng(4).normal(0, 1, (90, 36)).astype(np.float32), "locking", seed=1)
    ref.save(tmp_path / "ref.npz")
    forms = [
        "popping",
        "popping:0.7,locking:0.3",
        ref,
        str(tmp_path / "ref.npz"),
        tmp_path / "ref.npz",
        np.ones(SMALL["d_w"]),
    ]
    for style in forms:
        seq = gen.generate(feats, style=style, seed=0, size=(320, 240))
        assert seq.keypoints.shape == (30, 21, 2) and seq.size == (320, 240)
        assert np.isfinite(seq.keypoints).all()
    a = gen.generate(feats, "anime", seed=5).keypoints
    b = gen.generate(feats, "anime", seed=5).keypoints
    c = gen.generate(feats, "anime", seed=6).keypoints
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    mix = gen.style_embedding("popping:0.5,anime:0.5")
    np.testing.assert_allclose(mix, 0.5 * (gen.style_means[0] + gen.style_means[2]), atol=1e-6)
    with_init = gen.generate(feats, "anime", seed=5, init_pose=ref.keypoints[-1]).keypoints
    assert not np.allclose(with_init, a)
    with pytest.raises(InputError, match="init_pose"):
        gen.generate(feats, "anime", init_pose=np.zeros((5, 2)))


def _mirrored_by_hand(poses: np.ndarray) -> np.ndarray:
    """The mirror image of body-centred poses (..., 21, 2), written out here rather than taken
    from generator.sampling.mirror_normalized (the function an odd seed runs through, so a
    check built with it passes whatever it does): x -> -x, and each l_ joint trades places
    with the r_ joint of the same name."""
    from generator.contract.skeleton import JOINTS

    out = np.array(poses, np.float32, copy=True)
    out[..., 0] *= -1
    for name in JOINTS:
        if name.startswith("l_"):
            left, right = J[name], J["r_" + name[2:]]
            out[..., [left, right], :] = out[..., [right, left], :]
    return out


def test_an_odd_seed_dances_the_mirror_image_from_the_given_pose():
    """Seed parity picks the side that leads: with one initial pose, seeds 0 and 1 both start
    on it, and seed 1 is exactly the mirror image of what the model dances from that pose
    mirrored (the dance seed 0 gives when it is handed the mirrored pose)."""
    from generator.sampling import mirror_normalized

    gen = DanceGenerator.from_pretrained()
    feats = gen.stats.apply(np.random.default_rng(7).normal(0, 1, (90, 36)).astype(np.float32))
    c_s = gen.style_embedding("locking")
    start = gen.generate_normalized(feats, c_s, seed=0)[0][0]
    centre, scale = gen._pixel_frame((256, 256))
    pixels = lambda normed: normed * scale + centre  # noqa: E731
    left, _ = gen.generate_normalized(feats, c_s, seed=0, init_pose=pixels(start))
    right, _ = gen.generate_normalized(feats, c_s, seed=1, init_pose=pixels(start))
    from_mirror, _ = gen.generate_normalized(feats, c_s, seed=0, init_pose=pixels(_mirrored_by_hand(start)))
    assert np.abs(right[0] - start).mean() < 0.06 and np.abs(left[0] - start).mean() < 0.06
    np.testing.assert_allclose(right, _mirrored_by_hand(from_mirror), atol=1e-4)
    assert np.abs(right - left).mean() > 0.02  # body heights: another dance
    # and the generator's own mirror is that one: the left wrist goes where the right was, x negated
    np.testing.assert_allclose(mirror_normalized(right), _mirrored_by_hand(right))
    np.testing.assert_allclose(mirror_normalized(right)[:, J["l_wrist"]], right[:, J["r_wrist"]] * [-1, 1])


def test_every_seed_dances_a_body_of_one_height():
    """A drawn initial pose picks the dancer's proportions, not its size: with the shipped
    file's pose VAE, drawn poses' torsos range over +-20 %, so without the rescale one seed
    danced a body 0.8x and another 1.15x the height of the dances it learned from."""
    from generator.contract.skeleton import J, TORSO_TO_HEIGHT

    gen = DanceGenerator.from_pretrained()
    feats = gen.stats.apply(np.random.default_rng(7).normal(0, 1, (150, 36)).astype(np.float32))
    c_s = gen.style_embedding("popping")
    torsos = [
        np.linalg.norm(d[:, J["neck"]] - d[:, J["mid_hip"]], axis=-1)
        for d in (gen.generate_normalized(feats, c_s, seed=seed)[0] for seed in range(6))
    ]
    np.testing.assert_allclose([t.max() for t in torsos], 1 / TORSO_TO_HEIGHT, rtol=0.01)  # rigid, height 1
    np.testing.assert_allclose([t.min() for t in torsos], 1 / TORSO_TO_HEIGHT, rtol=0.01)


def test_bad_style_lists_known_ones(generator):
    gen, _, _ = generator
    feats = np.zeros((30, 36), np.float32)
    with pytest.raises(InputError, match="known styles: popping, locking, anime"):
        gen.generate(feats, style="tango")
    with pytest.raises(InputError, match="known styles"):
        gen.generate(feats, style="popping:0.5,salsa:0.5")
    with pytest.raises(InputError, match="prototype weights"):
        gen.generate(feats, style=np.ones(3))


def test_long_generation_has_bounded_seams(generator):
    gen, _, _ = generator
    gen.pin_feet = False  # the hand-over alone: pinned feet would calm the rest of this toy dance
    T = 3 * 60 * 30  # three minutes
    from scipy.ndimage import gaussian_filter1d

    feats = gaussian_filter1d(np.random.default_rng(5).normal(0, 3, (T, 36)), 4, axis=0).astype(np.float32)
    seq = gen.generate(feats, "popping", seed=0)
    assert len(seq) == T and np.isfinite(seq.keypoints).all()
    assert len(seq.meta["seams"]) > 10
    motion = np.median(frame_motion(seq.keypoints))
    assert motion > 1.0, f"the dance hardly moves ({motion:.2f} px a frame): seams are not tested"  # still: 0 <= 0
    check_seams(seq)
    # Planted fault: the hand-over without its fades (1 frame) jumps; the check sees it.
    gen.overlap, kept = 1, gen.overlap
    try:
        with pytest.raises(AssertionError, match="seam"):
            check_seams(gen.generate(feats, "popping", seed=0))
    finally:
        gen.overlap, gen.pin_feet = kept, True


def test_home_pull_holds_a_travelling_dancer_near_home_and_never_slides_a_still_one():
    """Long-term generation chains clips from where the last left the hips, so a dancer whose
    every clip steps the same way walks off the floor; ``home_pull`` takes it back home, and
    only while it moves (a body standing still stays put: the feet do not slide)."""
    cfg = GeneratorConfig(**{**SMALL, "z_init": 42})
    gen = DanceGenerator(
        DanceModel(cfg),
        FeatureStats(np.zeros(36, np.float32), np.ones(36, np.float32)),
        ["popping"],
        np.zeros((1, cfg.d_model), np.float32),
    )
    step = np.zeros((cfg.window, 42), np.float32)
    step[:, 0::2] = np.clip(np.arange(cfg.window) / (cfg.window / 2), 0, 1)[:, None] * 0.1  # step right, then stand
    # Each clip starts exactly where it is told (an identity pose "VAE") and steps 0.1 to the right.
    gen.model.pose_vae.encode = lambda pose: (pose, None)
    gen.model.generate_clip = lambda music, c_s, z, lengths=None, noise=None: (z[:, None] + torch.from_numpy(step))[
        :, : music.shape[1]
    ]
    feats, start = np.zeros((40 * cfg.window, 36), np.float32), np.zeros((21, 2), np.float32)

    def hip_path(pull):
        gen.home_pull = pull
        return gen.generate_normalized(feats, np.zeros(cfg.d_model, np.float32), seed=0, init_pose=start)[0][
            :, J["mid_hip"], 0
        ]

    free, pulled = hip_path(0.0), hip_path(0.5)
    assert np.ptp(free) > 3.0, f"without the pull the clips' steps should add up ({np.ptp(free):.2f})"
    still = np.abs(np.diff(free)) < 1e-7
    assert still.mean() > 0.1
    assert np.abs(np.diff(pulled))[still].max() < 1e-6, "the pull slid a body that stood still"
    assert np.ptp(pulled) < 0.3, f"the pull left the hips ranging {np.ptp(pulled):.2f} body heights"


def check_seams(seq) -> None:
    """No hand-over is a bigger step than the dance takes anyway: the worst seam jump is within
    the 99th percentile of the frame-to-frame motion away from the seams, and a typical seam
    (95th percentile) within the typical motion (95th percentile)."""
    motion, seams = frame_motion(seq.keypoints), np.asarray(seq.meta["seams"])
    at = np.maximum(motion[seams - 1], motion[seams])
    rest = np.setdiff1d(np.arange(len(motion)), np.concatenate([seams - 1, seams]))
    assert at.max() <= np.percentile(motion[rest], 99), (
        f"seam jump {at.max():.1f} px, the dance's own 99th percentile {np.percentile(motion[rest], 99):.1f} px"
    )
    assert np.percentile(at, 95) <= np.percentile(motion[rest], 95), "seams jump more than the dance moves"


def frame_motion(kp: np.ndarray) -> np.ndarray:
    """Largest joint displacement from each frame to the next (T - 1,)."""
    return np.linalg.norm(np.diff(kp, axis=0), axis=-1).max(-1)


def test_shipped_default_knows_the_real_styles():
    gen = DanceGenerator.from_pretrained()
    assert set(gen.styles) == {"cha-cha", "rumba", "waltz", "hiphop", "jazz", "modern"}
    seq = gen.generate(np.zeros((45, 36), np.float32), "locking", seed=0)
    assert seq.keypoints.shape == (45, 21, 2) and np.isfinite(seq.keypoints).all()
