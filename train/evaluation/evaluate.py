"""Table 1 of the paper, measured: every method dances the held-out songs of a data set and
is scored with ``train.evaluation.metrics`` and an independent style judge (``train.evaluation.style_judge``,
trained on the real training dances only).

Rows: the real dances (reference), the LSTM of Shlizerman et al. 2018, MelodyNet (Tang et
al. 2018), the synthetic world's rule-based choreographer (synthetic set only), and the
paper's model with and without the contrastive loss (generator files). Dancing2Music is
not implemented. ``train.evaluation.evaluate_report`` writes report.md and the figures.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from train.evaluation import distances, metrics
from generator.contract.constants import FPS
from generator.contract.errors import InputError

from train.evaluation.baselines import LSTMBaseline, MelodyNet, Pair, RuleBaseline, TrainBudget, make_pair
from train.evaluation.style_judge import StyleJudge, StyleJudgeConfig

BASELINES = ("lstm", "melodynet", "rule")


@dataclass
class EvalConfig:
    songs: int | None = 20  # held-out (song, style) pairs scored; None = all
    seconds: float | None = 30.0  # each held-out dance cut to this length; None = whole
    tolerance: float = 0.1  # s, beat hit window
    sigma: float = 0.1  # s, Beat Align Score
    intensity_window: float = 1.0  # s, sliding window of the intensity curves
    kinetic_clip: float = 5.0  # s, clips the kinetic features are taken over
    diversity_songs: int = 5  # songs danced from many initial poses
    diversity_poses: int = 10  # initial poses (seeds) per diversity song
    baselines: tuple = BASELINES
    baseline_steps: int = 300
    judge_steps: int = 400
    seed: int = 0


@dataclass
class EvalData:
    name: str  # "synthetic" | "ballroom"
    styles: list
    train: list  # [Pair]
    test: list  # [Pair]
    source: str


def load_data(root: str | Path, cfg: EvalConfig, cache_dir: str | None = None, log=print) -> EvalData:
    """Synthetic set (index.json: split train / val) or the ballroom folder (its own split)."""
    from train.data import datasets

    root = Path(root)
    if (root / "index.json").is_file():
        name, train_clips, test_clips = (
            "synthetic",
            datasets.load_synthetic(root, "train"),
            datasets.load_synthetic(root, "val"),
        )
        if "real music" in str(json.loads((root / "index.json").read_text()).get("source", "")):
            name = "real-music (rule dances of real songs)"  # train.corpus.real_music's set
    elif root.is_dir() and any(p.name.startswith("DANCE_") for p in root.iterdir()):
        name = "ballroom"
        train_clips = datasets.load_ballroom(root, "train", cache_dir=cache_dir)
        test_clips = datasets.load_ballroom(root, "test", cache_dir=cache_dir)
    else:
        raise InputError(root, "not a data set: expected a synthetic index.json or ballroom DANCE_* folders")
    if not train_clips or not test_clips:
        raise InputError(root, f"data set has {len(train_clips)} training and {len(test_clips)} held-out dances")
    pairs = lambda clips: [make_pair(c.song, c.style, c.features, c.poses) for c in clips]  # noqa: E731
    train, test = pairs(train_clips), pairs(test_clips)
    rng = np.random.default_rng(cfg.seed)
    if cfg.songs is not None and len(test) > cfg.songs:
        test = [test[i] for i in sorted(rng.choice(len(test), cfg.songs, replace=False))]
    if cfg.seconds is not None:
        n = int(round(cfg.seconds * FPS))
        test = [Pair(p.song, p.style, p.features[:n], p.keypoints[:n]) for p in test]
    styles = sorted({p.style for p in train})
    log(f"{name}: {len(train)} training dances, {len(test)} held-out dances, styles {styles}")
    return EvalData(name, styles, train, test, str(root))


# --- methods ---------------------------------------------------------------------------


class RealDances:
    """The reference row: the held-out real dance of each (song, style)."""

    name = "Real dance"

    def __init__(self, test: list[Pair]):
        self._by_key = {(p.song, p.style): p.keypoints for p in test}

    def dance(self, pair: Pair, seed: int = 0) -> np.ndarray:
        return self._by_key[(pair.song, pair.style)]


class Wrapped:
    """A baseline or generator as a method: dance(pair, seed) -> (T, 21, 2) body-centred."""

    def __init__(self, name: str, model, styles: list[str]):
        self.name, self.model, self.styles = name, model, styles

    def dance(self, pair: Pair, seed: int = 0) -> np.ndarray:
        return self.model.generate(pair.features, pair.style, seed=seed)


class GeneratorMethod(Wrapped):
    def dance(self, pair: Pair, seed: int = 0) -> np.ndarray:
        seq = self.model.generate(pair.features, style=pair.style, seed=seed)
        return metrics.normalized_keypoints(seq)


def load_generator(path: str, name: str, styles: list[str], log=print) -> GeneratorMethod | None:
    from generator.sampling import DanceGenerator

    gen = DanceGenerator.from_pretrained(None if path == "default" else path)
    missing = sorted(set(styles) - set(gen.styles))
    if missing:
        log(f"{name}: {path} does not know the styles {missing} (it knows {gen.styles}); row left out")
        return None
    return GeneratorMethod(name, gen, styles)


def _fit_or_load(cls, data: EvalData, budget: TrainBudget, store: Path | None, log):
    """Train a baseline, or reuse the one an earlier run with the same budget saved in ``store``."""
    path = (
        None if store is None else store / f"{cls.KIND}-{data.name}-{budget.steps}steps-seed{budget.seed}.safetensors"
    )
    if path is not None and path.is_file():
        model = cls.load(path)
        if model.styles == data.styles:
            log(f"{cls.name}: reusing {path}")
            return model
    model = cls.fit(data.train, data.styles, budget, log=log)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        model.save(path)
    return model


def train_baselines(data: EvalData, cfg: EvalConfig, log=print, store: str | None = None) -> tuple[list, dict]:
    """The requested baselines trained on ``data.train`` with the same step budget (or
    reused from ``store``, a folder of earlier ones); also returns {name: seconds}."""
    budget = TrainBudget(steps=cfg.baseline_steps, seed=cfg.seed)
    store = None if store is None else Path(store)
    methods, seconds = [], {}
    for b in cfg.baselines:
        t = time.perf_counter()
        if b == "lstm":
            methods.append(Wrapped("LSTM", _fit_or_load(LSTMBaseline, data, budget, store, log), data.styles))
        elif b == "melodynet":
            methods.append(Wrapped("MelodyNet", _fit_or_load(MelodyNet, data, budget, store, log), data.styles))
        elif b == "rule":
            from train.data.synthetic.choreography import STYLES

            if set(data.styles) - set(STYLES):
                log(f"rule-based choreographer knows only {list(STYLES)}; row left out on {data.name}")
                continue
            methods.append(Wrapped("Rule-based", RuleBaseline(data.styles), data.styles))
        else:
            raise InputError(None, f"unknown baseline {b!r}; known: {', '.join(BASELINES)}")
        seconds[methods[-1].name] = time.perf_counter() - t
    return methods, seconds


# --- scoring ---------------------------------------------------------------------------


def kinetic_clips(kp: np.ndarray, clip_frames: int) -> list[np.ndarray]:
    """Kinetic features of consecutive clips (the last partial clip dropped unless it is the only one)."""
    starts = list(range(0, max(1, len(kp) - clip_frames + 1), clip_frames))
    return [metrics.kinetic_features_2d(kp[s : s + clip_frames]) for s in starts if len(kp[s : s + clip_frames]) >= 3]


@dataclass
class Reference:
    """Real training dances seen through the judge: per-style embeddings (standardised by
    the mean and std of all of them, so FIDs are in units of the real spread), kinetic features."""

    embeddings: dict
    kinetic: np.ndarray
    mean: np.ndarray
    std: np.ndarray

    def standardise(self, emb: np.ndarray) -> np.ndarray:
        return (np.asarray(emb, np.float64) - self.mean) / self.std


def reference_stats(data: EvalData, judge: StyleJudge, cfg: EvalConfig) -> Reference:
    emb = {s: [] for s in data.styles}
    kin = []
    for p in data.train:
        emb[p.style].append(judge.window_embeddings(p.keypoints))
        kin += kinetic_clips(p.keypoints, int(cfg.kinetic_clip * FPS))
    emb = {s: np.concatenate(v) for s, v in emb.items() if v}
    every = np.concatenate(list(emb.values()))
    mean, std = every.mean(0), every.std(0) + 1e-8
    return Reference({s: (v - mean) / std for s, v in emb.items()}, np.stack(kin), mean, std)


@dataclass
class Scores:
    name: str
    beat_hit: float
    bas_music: float
    bas_dance: float
    intensity_corr: float
    style_fid: float
    diversity_fid: float | None
    style_accuracy: float
    fid_k: float
    div_k: float
    seconds: float
    extra: dict = field(default_factory=dict)


def _mean(values) -> float:
    """Mean over songs, skipping songs where the value is undefined (NaN)."""
    v = np.asarray(values, float)
    return float(v[~np.isnan(v)].mean()) if (~np.isnan(v)).any() else float("nan")


def score_method(
    method, data: EvalData, judge: StyleJudge, ref: Reference, cfg: EvalConfig, log=print
) -> tuple[Scores, dict]:
    """All Table 1 columns for one method; also {(song, style): dance} of its seed-0 dances."""
    t0 = time.perf_counter()
    ba = bm = bd = 0
    bas_m, bas_d, corr, predicted, kin, dances, motion = [], [], [], [], [], {}, []
    emb = {s: [] for s in data.styles}
    for p in data.test:
        kp = method.dance(p, seed=cfg.seed)
        dances[(p.song, p.style)] = kp
        mb, db = metrics.music_beats(p.features), metrics.dance_beats(kp)
        a, m = metrics.beat_hit_rate(mb, db, cfg.tolerance)
        ba, bm, bd = ba + a, bm + m, bd + len(db)
        bas_m.append(metrics.beat_align_score(mb, db, cfg.sigma, over="music"))
        bas_d.append(metrics.beat_align_score(mb, db, cfg.sigma, over="dance"))
        corr.append(metrics.intensity_correlation(p.features, kp, window=cfg.intensity_window))
        predicted.append(judge.predict(kp))
        emb[p.style].append(ref.standardise(judge.window_embeddings(kp)))
        kin += kinetic_clips(kp, int(cfg.kinetic_clip * FPS))
        motion.append(whole_body_row(p.features, kp, cfg.sigma))
    fids = [
        distances.frechet_distance(np.concatenate(v), ref.embeddings[s])
        for s, v in emb.items()
        if v and s in ref.embeddings and sum(map(len, v)) >= 2
    ]
    div = None
    if not isinstance(method, RealDances):
        groups = []
        for p in data.test[: cfg.diversity_songs]:
            groups.append(
                np.stack(
                    [
                        ref.standardise(judge.window_embeddings(method.dance(p, seed=cfg.seed + 1 + k))).mean(0)
                        for k in range(cfg.diversity_poses)
                    ]
                )
            )
        div = distances.diversity_fid(groups)
    kin = np.stack(kin)
    scores = Scores(
        method.name,
        ba / max(bm, 1),
        _mean(bas_m),
        _mean(bas_d),
        _mean(corr),
        float(np.mean(fids)),
        div,
        distances.style_accuracy(predicted, [p.style for p in data.test]),
        distances.fid_k(ref.kinetic, kin),
        distances.diversity_k(ref.kinetic, kin),
        time.perf_counter() - t0,
        {"Ba": ba, "Bm": bm, "Bd": bd, "motion": {k: _mean([m[k] for m in motion]) for k in motion[0]}},
    )
    log(
        f"{method.name}: beat hit {scores.beat_hit:.1%}, BAS {scores.bas_music:.3f}/{scores.bas_dance:.3f}, "
        f"style FID {scores.style_fid:.2f}, acc {scores.style_accuracy:.0%}, FID_k {scores.fid_k:.2f} "
        f"({scores.seconds:.0f} s)"
    )
    return scores, dances


def whole_body_row(features: np.ndarray, kp: np.ndarray, sigma: float) -> dict:
    """Whole-body motion of one dance (train.evaluation.metrics.whole_body_motion) and its BAS over
    music beats when shifted by half a beat (the control an on-beat dance must lose to)."""
    from train.evaluation.motion_report import half_beat_shift

    mb = metrics.music_beats(features)
    row = metrics.whole_body_motion(kp)
    row["bas_control"] = metrics.beat_align_score(
        mb, metrics.dance_beats(half_beat_shift(features, kp)), sigma, "music"
    )
    return row


def judge_for(data: EvalData, cfg: EvalConfig, path: str | None = None, log=print) -> StyleJudge:
    """Load a saved judge (its styles must match) or train one on the real training dances."""
    if path and Path(path).is_file():
        judge = StyleJudge.load(path)
        if judge.styles != data.styles:
            raise InputError(path, f"style judge knows {judge.styles}, the data set has {data.styles}")
        return judge
    return StyleJudge.fit(
        [p.keypoints for p in data.train],
        [p.style for p in data.train],
        StyleJudgeConfig(steps=cfg.judge_steps, seed=cfg.seed),
        log=log,
    )


def scores_json(rows: list[Scores], cfg: EvalConfig, data: EvalData) -> str:
    return json.dumps(
        {"data": data.name, "source": data.source, "config": asdict(cfg), "rows": [asdict(r) for r in rows]},
        indent=1,
        default=float,
    )
