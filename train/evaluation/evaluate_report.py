"""One evaluation run end to end: data, judge, methods, scores, then report.md, scores.json
and the PNG figures (Fig. 4 intensity curves, Fig. 3a/b style-embedding PCA, a strip of
generated vs reference dance)."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from train.evaluation import metrics
from generator.contract.constants import FPS
from generator.contract.files import atomic_path
from generator.contract.poses import PoseSequence
from generator.contract.skeleton import J
from renderer.labelmap import draw_skeleton

from train.evaluation import plots
from train.evaluation.evaluate import (
    EvalConfig,
    RealDances,
    judge_for,
    load_data,
    load_generator,
    reference_stats,
    score_method,
    scores_json,
    train_baselines,
)

# The paper's Table 1 (beat hit, style consistency FID, diversity FID); "-" = not given.
PAPER = {
    "Real dance": ("63.6%", "2.5", "-"),
    "LSTM": ("21%", "5.3", "-"),
    "MelodyNet": ("49%", "3.6", "-"),
    "Dancing2Music": ("68.5%", "2.9", "2.5"),
    "Ours": ("69.8%", "2.65", "2.9"),
    "Ours (no contrastive)": ("-", "-", "-"),
    "Rule-based": ("-", "-", "-"),
}


def to_pixels(kp: np.ndarray, size: int) -> np.ndarray:
    return kp * (0.7 * size) + np.array([0.5 * size, 0.55 * size])


def _fmt(v, pct=False, digits=3):
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:.1%}" if pct else f"{v:.{digits}g}"


# --- figures ---------------------------------------------------------------------------


def intensity_figure(pair, dances: dict, names: list[str], cfg: EvalConfig) -> np.ndarray:
    """Music RMS scaled by its own 1st-99th percentiles; every dance's speed on one common
    scale (the real dance's 99th percentile = 1), so a dance that barely moves looks flat."""
    key = (pair.song, pair.style)
    m, real = metrics.intensity_curves(pair.features, dances[names[0]][key], window=cfg.intensity_window)
    t = np.arange(len(m)) / FPS
    lo, hi = np.percentile(m, [1, 99])
    unit = max(np.percentile(real, 99), 1e-9)
    ax = plots.Axes(
        (0, t[-1]),
        (-0.02, 1.3),
        (1150, 380),
        f"Intensity ({pair.song}, {pair.style}, "
        f"{cfg.intensity_window:g} s window): music RMS scaled to [0, 1]; dance speed / real dance's 99th pct",
        "time (s)",
        margin=(50, 230, 40, 50),
    )
    ax.line(t, np.clip((m - lo) / max(hi - lo, 1e-9), -0.02, 1.3), (0, 0, 0), "music RMS", 3)
    for k, name in enumerate(names):
        _, d = metrics.intensity_curves(pair.features, dances[name][key], window=cfg.intensity_window)
        r = metrics.intensity_correlation(pair.features, dances[name][key], window=cfg.intensity_window)
        ax.line(t[: len(d)], np.clip(d / unit, -0.02, 1.3), plots.PALETTE[k % 8], f"{name} (r={r:.2f})")
    ax.vlines(metrics.music_beats(pair.features), (120, 120, 120))
    return ax.img


def style_embeddings(gen, pairs, max_clips: int = 6) -> tuple[np.ndarray, list[str]]:
    """The generator's own c_s of windows of real dances (for Fig. 3)."""
    W = gen.cfg.window
    out, labels = [], []
    for p in pairs:
        starts = np.linspace(0, max(0, len(p.keypoints) - W), min(max_clips, max(1, len(p.keypoints) // W)))
        for s in starts.round().astype(int):
            kp = to_pixels(p.keypoints[s : s + W], 256).astype(np.float32)
            seq = PoseSequence(kp, np.ones(kp.shape[:2], np.float32), FPS, (256, 256), p.style)
            out.append(gen.style_embedding(seq))
            labels.append(p.style)
    return np.stack(out), labels


def pca_panel(emb: np.ndarray | None, labels, styles, title) -> np.ndarray:
    if emb is None:
        ax = plots.Axes((0, 1), (0, 1), (480, 420), title)
        plots._text(ax.img, "no generator file given", (110, 210), 0.6)
        return ax.img
    x = emb - emb.mean(0)
    _, _, vt = np.linalg.svd(x, full_matrices=False)
    xy = x @ vt[:2].T
    pad = 0.08 * (xy.max(0) - xy.min(0) + 1e-9)
    ax = plots.Axes(
        (xy[:, 0].min() - pad[0], xy[:, 0].max() + pad[0]),
        (xy[:, 1].min() - pad[1], xy[:, 1].max() + pad[1]),
        (480, 420),
        title,
        "PC 1 (horizontal) / PC 2 (vertical)",
    )
    for k, s in enumerate(styles):
        sel = np.array([lab == s for lab in labels])
        ax.scatter(xy[sel, 0], xy[sel, 1], plots.PALETTE[k % 8], s)
    return ax.img


def strip_figure(
    pair, dances: dict, names: list[str], n_tiles: int = 8, step_s: float = 0.5, tile: int = 128
) -> np.ndarray:
    key = (pair.song, pair.style)
    T = len(pair.keypoints)
    start = max(0, min(int(2 * FPS), T - int(n_tiles * step_s * FPS) - 1))
    frames = [min(T - 1, start + int(round(k * step_s * FPS))) for k in range(n_tiles)]
    rows = []
    for name in names:
        kp = dances[name][key]
        # each tile centred on its own hip: travel across the floor would leave the frame
        tiles = [
            draw_skeleton(
                to_pixels(0.85 * (kp[f] - kp[f, J["mid_hip"]]), tile),
                np.ones(21),
                (tile, tile),
                image=np.full((tile, tile, 3), 30, np.uint8),
            )
            for f in frames
            if f < len(kp)
        ]
        rows.append((name, tiles))
    grid = plots.labelled_rows(rows, label_width=190)
    head = np.full((26, grid.shape[1], 3), 255, np.uint8)
    plots._text(head, f"{pair.song} ({pair.style}): frames every {step_s:g} s from {start / FPS:.1f} s", (8, 18), 0.5)
    return np.concatenate([head, grid], 0)


# --- report ----------------------------------------------------------------------------


def report_markdown(rows, data, cfg, command, timings, notes, figures) -> str:
    head = (
        "| Method | Beat hit Ba/Bm | BAS over music beats | BAS over dance beats | Intensity r | "
        "Style FID ↓ | Diversity FID ↑ | Style acc. | FID_k ↓ | Div_k | Paper: beat hit | "
        "Paper: style consistency | Paper: diversity |"
    )
    lines = [
        f"# Evaluation on the {data.name} set",
        "",
        f"Made by: `{command}`",
        "",
        f"Held-out dances: {len(data.test)} (cut to {cfg.seconds or 'full'} s); training dances "
        f"(baselines, style judge, FID references): {len(data.train)}; styles: {', '.join(data.styles)}.",
        "",
        head,
        "|" + "---|" * 13,
    ]
    for r in rows:
        p = PAPER.get(r.name, ("-", "-", "-"))
        lines.append(
            f"| {r.name} | {_fmt(r.beat_hit, True)} ({r.extra['Ba']}/{r.extra['Bm']}; Bd {r.extra['Bd']}) | "
            f"{_fmt(r.bas_music)} | {_fmt(r.bas_dance)} | {_fmt(r.intensity_corr)} | {_fmt(r.style_fid)} | "
            f"{_fmt(r.diversity_fid)} | {_fmt(r.style_accuracy, True)} | {_fmt(r.fid_k)} | {_fmt(r.div_k)} | "
            f"{p[0]} | {p[1]} | {p[2]} |"
        )
    done = {r.name for r in rows}
    for name, p in PAPER.items():
        if name not in done and p[0] != "-":
            why = "not implemented" if name == "Dancing2Music" else "not evaluated here"
            lines.append(f"| {name} | {why} | | | | | | | | | {p[0]} | {p[1]} | {p[2]} |")
    lines += [
        "",
        "## Whole-body motion",
        "",
        "Means over the held-out dances; in brackets the ratio to the first row's (the real dances). Hip "
        "range = 5-95th percentile of the mid hip (x: travel, y: bounce), speeds in body heights/s, bone CV = "
        "std/mean of each limb's length (0 = rigid). BAS control = the dance shifted by half a beat.",
        "",
        "| Method | BAS music (control) | hip range x | hip range y | hip speed | ankle speed | joint speed | "
        "bone CV median / worst |",
        "|" + "---|" * 8,
    ]
    ref = rows[0].extra.get("motion", {}) if rows else {}
    for r in rows:
        m = r.extra.get("motion")
        if not m:
            continue
        q = lambda k: f"{m[k]:.3f} ({m[k] / ref[k]:.2f}x)" if ref.get(k) else f"{m[k]:.3f}"  # noqa: E731
        lines.append(
            f"| {r.name} | {_fmt(r.bas_music)} ({_fmt(m['bas_control'])}) | {q('hip_range_x')} | "
            f"{q('hip_range_y')} | {q('hip_speed')} | {q('ankle_speed')} | {q('joint_speed')} | "
            f"{m['bone_cv_median']:.3f} / {m['bone_cv_worst']:.3f} |"
        )
    lines += [
        "",
        "## How each column is measured",
        "",
        f"- **Beat hit Ba/Bm**: music beats Bm = librosa's beat tracker on the onset envelope (the features' "
        f"beat flags); dance beats = local minima of the mean joint speed that lie at least 50% below the "
        f"peak of the previous 0.35 s (`train.evaluation.metrics.dance_beats`); Ba = music beats matched one-to-one "
        f"by a dance beat within ±{cfg.tolerance:g} s; summed over all songs, then Ba/Bm. Bd = all dance beats (a jittery dance has many; see BAS over dance beats).",
        f"- **BAS** (σ = {cfg.sigma:g} s): mean of exp(-d²/2σ²) to the nearest beat of the other kind, "
        "averaged over music beats (Bailando) or over dance beats (AIST++/FACT); mean over songs.",
        f"- **Intensity r**: Pearson correlation of music RMS and dance speed, each averaged over a "
        f"{cfg.intensity_window:g} s sliding window (Fig. 4); mean over songs.",
        "- **Style FID**: Fréchet distance between the independent style judge's window embeddings of the "
        "generated dances and of the real training dances of the same style, averaged over styles; embeddings "
        "standardised per dimension by all real training windows (so 1 ~ one real standard deviation).",
        f"- **Diversity FID**: {cfg.diversity_songs} songs each danced from {cfg.diversity_poses} initial "
        "poses (seeds); per song the spread tr(cov) of the dances' mean judge embeddings = the Fréchet "
        "distance of their Gaussian to its own mean; averaged. 0 = the initial pose changes nothing.",
        "- **Style acc.**: the judge's predicted style (mean log-probability over 4 s windows) = the asked one.",
        f"- **FID_k / Div_k**: 63-d 2D kinetic features (per joint: horizontal and vertical kinetic energy, "
        f"mean |acceleration|) of {cfg.kinetic_clip:g} s clips, standardised by the real training clips; "
        "Fréchet distance to the real training clips / mean pairwise distance (Bailando's recipe in 2D).",
        "- The style judge (`train.evaluation.style_judge`) is a 1D-conv net trained on the real training dances only "
        f"({cfg.judge_steps} steps); it shares nothing with the generators judged.",
        "- The paper's numbers are from its own data set and its own (unpublished) encoder; they are "
        "given for reference only and are not on the same scale as ours.",
        "",
        "## Timings (2-core CPU)",
        "",
    ]
    lines += [f"- {k}: {v:.0f} s" for k, v in timings.items()]
    if notes:
        lines += ["", "## Notes", ""] + [f"- {n}" for n in notes]
    lines += ["", "## Figures", ""] + [f"![{t}]({f})\n\n{t}\n" for f, t in figures]
    return "\n".join(lines) + "\n"


def run_evaluation(
    data_dir,
    out_dir,
    cfg: EvalConfig,
    generator: str | None = None,
    generator_no_contrastive: str | None = None,
    judge_path: str | None = None,
    cache_dir: str | None = None,
    command: str = "",
    log=print,
    baseline_store: str | None = None,
    notes: list[str] | None = None,
    generator_paper: str | None = None,
) -> Path:
    """Evaluate every method and write OUT_DIR (report.md, scores.json, judge, PNGs) atomically."""
    t_all = time.perf_counter()
    timings, notes = {}, list(notes or [])
    data = load_data(data_dir, cfg, cache_dir, log)
    methods = [RealDances(data.test)]
    gens = {}
    for path, name in (
        (generator, "Ours"),
        (generator_no_contrastive, "Ours (no contrastive)"),
        (generator_paper, "Ours, paper-faithful"),
    ):
        if path:
            m = load_generator(path, name, data.styles, log)
            if m is None:
                notes.append(f"{name} ({path}) does not know this data set's styles: row left out.")
            else:
                methods.append(m)
                gens[name] = m.model
    t = time.perf_counter()
    judge = judge_for(data, cfg, judge_path, log)
    ref = reference_stats(data, judge, cfg)
    timings["style judge + references"] = time.perf_counter() - t
    t = time.perf_counter()
    baselines, train_s = train_baselines(data, cfg, log, baseline_store)
    methods += baselines
    for k, v in train_s.items():
        timings[f"train (or load) {k} ({cfg.baseline_steps} steps)"] = v
    if "rule" in cfg.baselines and "Rule-based" not in [m.name for m in baselines]:
        notes.append("Rule-based choreographer left out: it only knows the synthetic world's styles.")
    rows, dances = [], {}
    for m in methods:
        s, d = score_method(m, data, judge, ref, cfg, log)
        rows.append(s)
        dances[m.name] = d
        timings[f"evaluate {m.name}"] = s.seconds
    if data.name == "ballroom":
        notes.append(
            "Ballroom: the music offset of the mocap is unverified (see train.data.datasets.load_ballroom), "
            "so the beat columns of the real dances there are not ground truth."
        )
    figures = []
    with atomic_path(out_dir, suffix="") as tmp:
        tmp.mkdir()
        names = [m.name for m in methods]
        plots.save_png(tmp / "intensity.png", intensity_figure(data.test[0], dances, names[:4], cfg))
        figures.append(("intensity.png", "Fig. 4: intensity of the music (RMS) and of each dance (speed)."))
        panels = []
        for name, title in (
            ("Ours (no contrastive)", "(a) without contrastive loss"),
            ("Ours", "(b) with contrastive loss"),
        ):
            emb, labels = style_embeddings(gens[name], data.train + data.test) if name in gens else (None, None)
            panels.append(pca_panel(emb, labels, data.styles, f"{title}: PCA of c_s"))
        plots.save_png(tmp / "style_pca.png", plots.hstack(panels))
        figures.append(
            (
                "style_pca.png",
                "Fig. 3a/b: PCA of the generator's style embeddings c_s of real "
                "dance windows, without and with the contrastive loss.",
            )
        )
        plots.save_png(tmp / "strip.png", strip_figure(data.test[0], dances, names))
        figures.append(("strip.png", "Generated vs reference dance (top row: the real dance)."))
        judge.save(tmp / "style_judge.safetensors")
        timings["total"] = time.perf_counter() - t_all
        (tmp / "scores.json").write_text(scores_json(rows, cfg, data))
        (tmp / "report.md").write_text(report_markdown(rows, data, cfg, command, timings, notes, figures))
    log(f"report written to {out_dir}/report.md ({timings['total']:.0f} s)")
    return Path(out_dir)
