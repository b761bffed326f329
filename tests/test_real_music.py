"""The real-music corpus and its data set, the kinematic output and the sequence
discriminator: built from a .deb as apt would give it, danced by the rule choreographer,
loaded by the generator trainer; limbs that cannot stretch; a discriminator that learns."""

from __future__ import annotations

import json
import shutil
import subprocess

import numpy as np
import pytest
import torch

from conftest import write_drum_song
from generator.contract.constants import SAMPLE_RATE
from generator.contract.errors import InputError
from train.corpus.real_music import MANIFEST, build_corpus, read_manifest, training_songs, write_real_set
from tests.tiny import TINY_GENERATOR

VALIDATION = {"calmrace-ks.ogg", "hr-domina-hunting.ogg", "chipdisko.ogg"}


def test_shipped_manifest_lists_licences_and_never_the_validation_songs():
    m = read_manifest(MANIFEST)
    songs = training_songs(m)
    assert sum(s["seconds"] for s in songs) >= 60 * 60
    assert all(s["licence"] and s["package"] and s["version"] for s in m["songs"])
    excluded = {s["file"].rsplit("/", 1)[-1] for s in m["songs"] if s.get("excluded")}
    assert excluded == VALIDATION
    assert not VALIDATION & {s["file"].rsplit("/", 1)[-1] for s in songs}
    assert len({s["id"] for s in m["songs"]}) == len(m["songs"])


@pytest.fixture
def fake_deb(tmp_path):
    """A package holding two songs (and one the manifest excludes), as `apt-get download` gives it."""
    if shutil.which("dpkg-deb") is None:
        pytest.fail("dpkg-deb not found (Debian's dpkg): the corpus is built with it")
    root = tmp_path / "pkg"
    (root / "DEBIAN").mkdir(parents=True)
    (root / "DEBIAN" / "control").write_text(
        "Package: fake-music\nVersion: 1.0\nArchitecture: all\nMaintainer: test <t@example.org>\nDescription: songs\n"
    )
    music = root / "usr" / "share" / "fake"
    music.mkdir(parents=True)
    for name, seconds in (("a.wav", 6.0), ("b.wav", 5.0), ("held_out.wav", 5.0)):
        write_drum_song(music / name, seconds, SAMPLE_RATE)
    debs = tmp_path / "debs"
    debs.mkdir()
    subprocess.run(
        ["dpkg-deb", "--root-owner-group", "-b", str(root), str(debs / "fake-music_1.0_all.deb")],
        check=True,
        capture_output=True,
    )
    songs = [
        {
            "id": f"fake_{n}",
            "package": "fake-music",
            "version": "1.0",
            "file": f"usr/share/fake/{n}.wav",
            "licence": "CC0-1.0",
            "seconds": 5.0,
            "excluded": None,
        }
        for n in ("a", "b")
    ]
    songs.append(
        {
            "id": "fake_held_out",
            "package": "fake-music",
            "version": "1.0",
            "file": "usr/share/fake/held_out.wav",
            "licence": "CC0-1.0",
            "seconds": 5.0,
            "excluded": "validation song",
        }
    )
    manifest = tmp_path / "manifest.json"
    manifest.write_text(json.dumps({"kind": "dance2video-real-music", "version": 1, "songs": songs}))
    return debs, manifest


def test_corpus_from_a_deb_to_a_training_set(tmp_path, fake_deb, one_thread):
    from train.data.datasets import load_synthetic

    debs, manifest = fake_deb
    index = build_corpus(tmp_path / "corpus", debs, manifest, log=lambda m: None)
    assert [r["id"] for r in index["songs"]] == ["fake_a", "fake_b"]  # the excluded song stays out
    assert sorted(p.name for p in (tmp_path / "corpus" / "songs").iterdir()) == ["fake_a.wav", "fake_b.wav"]
    assert abs(index["songs"][0]["seconds"] - 6.0) < 0.05
    assert 100 <= index["songs"][0]["tempo"] <= 140 or 50 <= index["songs"][0]["tempo"] <= 70  # 120 BPM kicks
    with pytest.raises(InputError, match="exists"):
        build_corpus(tmp_path / "corpus", debs, manifest)

    data = write_real_set(
        tmp_path / "corpus", tmp_path / "set", seeds=2, val_fraction=0.0, teacher="rule", log=lambda m: None
    )
    assert len(data["items"]) == 2 * 3 * 2  # songs x styles x dancers
    clips = load_synthetic(tmp_path / "set", "train")
    assert len(clips) == 12 and {c.style for c in clips} == {"popping", "locking", "anime"}
    a = [c for c in clips if c.song == "fake_a" and c.style == "locking"]
    assert len(a) == 2 and len(a[0]) == 180
    assert np.abs(a[0].poses.keypoints - a[1].poses.keypoints).mean() > 1.0  # two different dancers


def test_a_package_without_a_listed_file_is_refused(tmp_path, fake_deb):
    debs, manifest = fake_deb
    m = json.loads(manifest.read_text())
    m["songs"][0]["file"] = "usr/share/fake/missing.wav"
    manifest.write_text(json.dumps(m))
    with pytest.raises(InputError, match="not in the package"):
        build_corpus(tmp_path / "corpus", debs, manifest, log=lambda m: None)
    assert not (tmp_path / "corpus").exists()  # nothing half-built


def test_kinematic_output_keeps_every_bone_and_trains(one_thread):
    from generator.model import DanceModel, GeneratorConfig, bone_lengths

    torch.manual_seed(0)
    cfg = GeneratorConfig(**TINY_GENERATOR, kinematic=True)
    model = DanceModel(cfg)
    pose = model.generate_clip(torch.randn(3, 30, 36), torch.randn(3, 16), torch.randn(3, 4))
    lengths = bone_lengths(pose)  # (3, 30, 20)
    assert torch.allclose(lengths, lengths[:, :1].expand_as(lengths), atol=1e-5)
    fixed = torch.rand(3, 20) + 0.1
    pose = model.generate_clip(torch.randn(3, 30, 36), torch.randn(3, 16), torch.randn(3, 4), lengths=fixed)
    assert torch.allclose(bone_lengths(pose), fixed[:, None].expand(3, 30, 20), atol=1e-5)


def test_the_discriminator_learns_to_tell_a_frozen_dance(one_thread):
    """Trained 120 steps on toy dances against frozen copies of them, it scores the
    real ones higher; a planted fault (no training) leaves it unable to."""
    from train.generator_training.motion_gan import MotionDiscriminator, discriminator_loss
    from train.data.windows import make_toy_clips
    from train.evaluation.metrics import normalized_keypoints

    clips = make_toy_clips(n_songs=2, seconds=4.0, seed=1)
    real = torch.tensor(
        np.stack([normalized_keypoints(c.poses)[:60].reshape(60, -1) for c in clips]), dtype=torch.float32
    )
    frozen = real[:, :1].expand_as(real).clone()
    music = torch.tensor(np.stack([c.features[:60] for c in clips]))
    style = torch.zeros(len(clips), dtype=torch.long)

    def margin(disc):
        with torch.no_grad():
            return float(disc(real, music, style, 30.0).mean() - disc(frozen, music, style, 30.0).mean())

    torch.manual_seed(0)
    disc = MotionDiscriminator(n_styles=1)
    untrained = margin(disc)
    opt = torch.optim.Adam(disc.parameters(), lr=disc.cfg.lr, betas=disc.cfg.betas)
    first = None
    for _ in range(120):
        loss = discriminator_loss(disc(real, music, style, 30.0), disc(frozen, music, style, 30.0))
        first = float(loss.detach()) if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss.detach()) < first - 0.5
    assert margin(disc) > 0.5 > abs(untrained)


def test_adversarial_training_logs_and_resumes_with_its_discriminator(tmp_path, one_thread):
    """The trainer with the discriminator on: its losses are logged, its state is in the
    checkpoint, and a resumed run carries on from it."""
    import csv
    from generator.model import GeneratorConfig
    from generator.sampling import DanceGenerator
    from train.generator_training.trainer import GeneratorTrainConfig, train
    from train.data.windows import make_toy_clips

    clips = make_toy_clips(n_songs=2, seconds=4.0, seed=3)
    mcfg = dict(**TINY_GENERATOR, kinematic=True, lambda_adv=0.1, lambda_travel=0.3)
    run = tmp_path / "run"
    train(
        "toy",
        run,
        GeneratorTrainConfig(steps=4, batch_size=4, warmup=1, save_every=2, threads=1),
        GeneratorConfig(**mcfg),
        progress=False,
        clips=(clips[:-1], clips[-1:]),
    )
    from train.run.checkpoint import read_checkpoint

    step, state = read_checkpoint(run / "checkpoint.safetensors")
    assert step == 4 and "disc" in state["models"] and "opt_d" in state["optimizers"]
    train(
        "toy",
        run,
        GeneratorTrainConfig(steps=6, batch_size=4, warmup=1, save_every=2, threads=1),
        GeneratorConfig(**mcfg),
        resume=True,
        progress=False,
        clips=(clips[:-1], clips[-1:]),
    )
    rows = list(csv.DictReader(open(run / "log.csv")))
    assert [int(r["step"]) for r in rows] == list(range(1, 7))
    assert all(np.isfinite(float(r["adv"])) and float(r["disc"]) > 0 for r in rows)
    gen = DanceGenerator.from_pretrained(run / "generator.safetensors")
    assert gen.cfg.kinematic and gen.cfg.lambda_adv == 0.1


def _rule_windows(styles=("popping", "locking", "anime"), n_songs=2, frames=90, hop=45):
    """(windows (N, frames, 42) in body heights, style ids) of rule dances to procedural songs."""
    from generator.music import music_features
    from train.evaluation.metrics import normalized_keypoints
    from train.data.synthetic.choreography import choreograph
    from train.data.synthetic.music import make_song

    xs, ys = [], []
    for k in range(n_songs):
        f = music_features(make_song(930 + k, 9.0, tempo=110.0 + 10 * k).music())
        for i, style in enumerate(styles):
            kp = normalized_keypoints(choreograph(f, style, seed=k))
            for s in range(0, len(kp) - frames + 1, hop):
                xs.append(kp[s : s + frames].reshape(frames, -1))
                ys.append(i)
    return torch.tensor(np.stack(xs), dtype=torch.float32), torch.tensor(ys)


def test_the_style_critic_learns_the_styles_from_motion_alone(one_thread):
    """Trained on rule dances (no style input), its loss falls and it names the style of dances
    to another song (most windows of 3 s); untrained, it cannot (the planted fault)."""
    import torch.nn.functional as F
    from train.generator_training.motion_gan import MotionStyleClassifier

    x, y = _rule_windows(n_songs=4)
    x_test, y_test = _rule_windows(n_songs=5)
    x_test, y_test = x_test[len(x) :], y_test[len(y) :]  # the fifth song's windows only
    torch.manual_seed(0)
    critic = MotionStyleClassifier(3)

    def accuracy():
        with torch.no_grad():
            return float((critic(x_test, 30.0).argmax(1) == y_test).float().mean())

    untrained = accuracy()
    opt = torch.optim.Adam(critic.parameters(), lr=critic.cfg.lr, betas=critic.cfg.betas)
    first = None
    for _ in range(200):
        loss = F.cross_entropy(critic(x, 30.0), y)
        first = float(loss.detach()) if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss.detach()) < 0.5 * first
    assert accuracy() >= 0.65 > untrained + 0.25  # chance: 0.33 (measured 0.73)


def test_the_spread_term_pays_for_range_wherever_it_falls():
    """spread_l1: 0 for the target itself and for the target shifted in time (phase-free), large
    for the mean pose held still (what L1 alone converges to)."""
    from generator.model import spread_l1

    x, _ = _rule_windows(styles=("locking",), n_songs=1)
    mask = torch.ones(x.shape[0], x.shape[1], 21)
    shifted = torch.roll(x, 15, dims=1)
    still = x.mean(1, keepdim=True).expand_as(x)
    assert float(spread_l1(x, x, mask)) < 1e-4
    assert float(spread_l1(shifted, x, mask)) < 0.2 * float(spread_l1(still, x, mask))
    assert float(spread_l1(still, x, mask)) > 0.01


def test_the_accel_term_pays_for_shaking_on_the_spot_not_for_a_late_hit():
    """accel_l1: a choreography shifted by a frame costs little; the same dance with a small
    frame-to-frame shake added (what the speed terms alone reward) costs several times more,
    though its positions are as close to the choreography."""
    from generator.model import accel_l1, masked_l1

    x, _ = _rule_windows(styles=("popping",), n_songs=1)
    mask = torch.ones(x.shape[0], x.shape[1], 21)
    late = torch.roll(x, 1, dims=1)
    sign = (torch.arange(x.shape[1]) % 2 * 2 - 1).float()[None, :, None]
    shaken = x + 0.002 * sign  # 0.2 % of the body height
    assert float(accel_l1(x, x, mask)) < 1e-6
    assert float(masked_l1(shaken, x, mask)) <= float(masked_l1(late, x, mask)) * 1.5
    assert float(accel_l1(shaken, x, mask)) > 3 * float(accel_l1(late, x, mask))


def test_the_pose_l1_can_leave_the_hips_path_to_the_sign_free_terms():
    """pose_l1 at root weight 1 is the plain L1; at 0 a dance that travels the other way
    (the mirror of its path) costs nothing more than the dance itself, while a wrong arm
    still costs."""
    from generator.contract.skeleton import J
    from generator.model import masked_l1, pose_l1

    x, _ = _rule_windows(styles=("anime",), n_songs=1)
    mask = torch.ones(x.shape[0], x.shape[1], 21)
    j = x.view(*x.shape[:2], 21, 2)
    path = j[:, :, J["mid_hip"] : J["mid_hip"] + 1].clone()
    path[..., 1] = 0  # the sideways part of the hip's path
    other_way = (j - 2 * (path - path[:, :1])).reshape(x.shape)  # the whole body goes the other way
    assert float((other_way - x).abs().max()) > 0.01  # it does travel
    torch.testing.assert_close(pose_l1(other_way, x, mask, 1.0), masked_l1(other_way, x, mask))
    assert float(pose_l1(other_way, x, mask, 0.0)) < 1e-6
    wrong_arm = j.clone()
    wrong_arm[:, :, J["r_wrist"]] += 0.1
    assert float(pose_l1(wrong_arm.reshape(x.shape), x, mask, 0.0)) > 0.002


def test_the_spectrum_term_is_phase_free_and_catches_shaking_and_standing_still():
    """spectrum_log_l1: the choreography 8 frames late costs far less than the same dance
    with a small shake added, and that less than the mean pose held still."""
    from generator.model import spectrum_log_l1

    x, _ = _rule_windows(styles=("anime",), n_songs=1)
    target, late = x[:, 8:], x[:, :-8]
    mask = torch.ones(target.shape[0], target.shape[1], 21)
    sign = (torch.arange(target.shape[1]) % 2 * 2 - 1).float()[None, :, None]
    shaken = target + 0.002 * sign
    still = target.mean(1, keepdim=True).expand_as(target)
    cost = lambda y: float(spectrum_log_l1(y, target, mask, 0.001))  # noqa: E731
    assert cost(target) < 1e-6
    assert cost(late) < 0.7 * cost(shaken) < 0.7 * cost(still)  # measured 0.24, 0.45, 0.68
