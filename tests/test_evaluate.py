"""The evaluation end to end on a tiny hand-made synthetic-layout set: baselines train, the
judge tells styles apart, the real row scores its known beats, the command writes its report."""

import json

import numpy as np
import pytest
import torch

from generator.contract.constants import BEAT, N_FEATURES, RMS
from generator.contract.poses import PoseSequence
from test_metrics import FPS, standing_pose
from train.evaluation.baselines import LSTMBaseline, MelodyNet, TrainBudget, make_pair
from train.cli import main
from train.evaluation.style_judge import StyleJudge, StyleJudgeConfig
from tests.tiny import TINY_GENERATOR

STYLES = {"sway": (0, 40.0), "bounce": (1, 15.0)}  # axis of motion, amplitude in pixels


pytestmark = pytest.mark.usefixtures("one_thread")


def song(seed, n=240, beat=16):
    rng = np.random.default_rng(seed)
    f = rng.normal(size=(n, N_FEATURES)).astype(np.float32)
    f[:, BEAT] = 0
    f[beat // 2 :: beat, BEAT] = 1
    f[:, RMS] = 0.1 + 0.05 * np.sin(np.arange(n) / 40.0)
    return f


def dance(features, style):
    """Stops exactly on the flagged beats, along x (sway) or y (bounce)."""
    axis, amp = STYLES[style]
    beats = np.flatnonzero(features[:, BEAT] > 0.5)
    period = np.median(np.diff(beats))
    t = np.arange(len(features))
    kp = standing_pose()[None].repeat(len(features), 0)
    kp[..., axis] += (amp * np.cos(np.pi * (t - beats[0]) / period))[:, None]
    return PoseSequence(kp, None, fps=FPS, size=(256, 256), style=style)


@pytest.fixture(scope="module")
def synth_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    for sub in ("features", "dances"):
        (root / sub).mkdir()
    items = []
    for k in range(6):
        f = song(k)
        np.savez_compressed(root / "features" / f"song{k:03d}.npz", features=f)
        for style in STYLES:
            dance(f, style).save(root / "dances" / f"song{k:03d}_{style}.npz")
            items.append(
                {
                    "song": f"song{k:03d}",
                    "style": style,
                    "split": "val" if k >= 4 else "train",
                    "features": f"features/song{k:03d}.npz",
                    "dance": f"dances/song{k:03d}_{style}.npz",
                    "audio": "",
                    "beats": "",
                }
            )
    (root / "index.json").write_text(
        json.dumps({"kind": "dance2video-synth", "version": 1, "fps": FPS, "styles": list(STYLES), "items": items})
    )
    return root


def pairs(seeds, styles=STYLES):
    return [make_pair(f"s{k}", s, song(k), dance(song(k), s)) for k in seeds for s in styles]


def test_baselines_learn_and_dance_every_frame(tmp_path):
    torch.manual_seed(0)
    train = pairs(range(3))
    budget = TrainBudget(steps=40, batch=8, window=60)
    for cls in (LSTMBaseline, MelodyNet):
        model = cls.fit(train, sorted(STYLES), budget)
        assert np.mean(model.losses[-5:]) < 0.5 * np.mean(model.losses[:5]), cls.__name__
        out = model.generate(train[0].features, "sway", seed=1)
        assert out.shape == (len(train[0].features), 21, 2) and np.isfinite(out).all()
        model.save(tmp_path / "b.safetensors")
        np.testing.assert_allclose(
            cls.load(tmp_path / "b.safetensors").generate(train[0].features, "sway", seed=1), out, rtol=1e-5, atol=1e-5
        )


def test_style_judge_tells_the_styles_apart(tmp_path):
    train = pairs(range(3))
    judge = StyleJudge.fit(
        [p.keypoints for p in train], [p.style for p in train], StyleJudgeConfig(steps=60, window=60, hop=30)
    )
    test = pairs([7, 8])
    assert [judge.predict(p.keypoints) for p in test] == [p.style for p in test]
    judge.save(tmp_path / "j.safetensors")
    again = StyleJudge.load(tmp_path / "j.safetensors")
    np.testing.assert_allclose(
        again.window_embeddings(test[0].keypoints), judge.window_embeddings(test[0].keypoints), rtol=1e-5, atol=1e-6
    )


def tiny_generator(path, styles):
    """An untrained small dance generator that knows ``styles`` (what --generator is handed)."""
    from generator.model import DanceModel, GeneratorConfig
    from generator.music import FeatureStats
    from generator.sampling import save_generator

    torch.manual_seed(0)
    cfg = GeneratorConfig(**TINY_GENERATOR, dropout=0.0)
    stats = FeatureStats(np.zeros(N_FEATURES, np.float32), np.ones(N_FEATURES, np.float32))
    means = np.random.default_rng(0).normal(0, 0.5, (len(styles), cfg.d_model)).astype(np.float32)
    save_generator(path, DanceModel(cfg).eval(), stats, list(styles), means)
    return path


def test_evaluate_command_writes_the_report(synth_dir, tmp_path, capsys):
    out = tmp_path / "report"
    gen = tiny_generator(tmp_path / "gen.safetensors", STYLES)
    rc = main(
        [
            "evaluate",
            "--data",
            str(synth_dir),
            "-o",
            str(out),
            "--baselines",
            "lstm",
            "--baseline-steps",
            "3",
            "--judge-steps",
            "30",
            "--diversity-songs",
            "1",
            "--diversity-poses",
            "2",
            "--songs",
            "0",
            "--generator",
            str(gen),
            "--generator-no-contrastive",
            "default",
        ]
    )  # the shipped one knows other styles
    assert rc == 0
    scores = json.loads((out / "scores.json").read_text())
    rows = {r["name"]: r for r in scores["rows"]}
    assert set(rows) == {"Real dance", "Ours", "LSTM"}
    real = rows["Real dance"]
    # the real dances stop on every flagged beat (the first one sits at the song's edge)
    assert real["beat_hit"] > 0.9 and real["bas_dance"] > 0.95
    assert real["diversity_fid"] is None and rows["LSTM"]["diversity_fid"] == pytest.approx(0, abs=1e-6)
    ours = rows["Ours"]  # an untrained generator is scored, and below the real dances
    assert 0 <= ours["beat_hit"] < real["beat_hit"] and 0 <= ours["style_accuracy"] <= 1
    assert ours["diversity_fid"] is not None and ours["diversity_fid"] > 0  # seeds differ: not a copy
    text = (out / "report.md").read_text()
    # The table holds the measured scores (not only the paper's columns).
    for name, r in rows.items():
        assert f"| {name} | {r['beat_hit']:.1%} (" in text, name
    assert "Dancing2Music | not implemented" in text
    assert "Ours (no contrastive) (default) does not know this data set's styles" in text
    for png in ("intensity.png", "style_pca.png", "strip.png"):
        assert (out / png).stat().st_size > 1000


def test_evaluate_rejects_bad_input(tmp_path, capsys):
    assert main(["evaluate", "--data", str(tmp_path), "-o", str(tmp_path / "r")]) == 2
    assert "not a data set" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()
