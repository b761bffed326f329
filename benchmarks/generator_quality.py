"""Generator quality on held-out songs of a synthetic set: prints a table.

  python benchmarks/generator_quality.py --data /work/data/synth [--weights W] [--ablation W_NO_CONTRASTIVE]

- Beat Align Score (sigma 0.1 s; over music beats and over dance beats) of generated dances,
  of the ground-truth dances on the same songs, and of the generated dances shifted by half
  a beat (the control).
- Style accuracy of an independent classifier (logistic regression on motion statistics of
  4 s windows, trained only on the ground-truth training dances) on generated dances.
- Same music, different styles vs same style, two seeds (0 and 1: the other side leads; 0 and
  2: the same side): mean pose distance.
- kNN (k = 5) accuracy of style embeddings of held-out 4 s windows against the training
  windows, for the model and (optionally) a model trained without the contrastive loss.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

SIGMA = 0.1  # seconds


def beat_scores(features, kp, fps=30.0):
    from train.evaluation.metrics import beat_align_score, dance_beats, music_beats

    mb, db = music_beats(features, fps), dance_beats(kp, fps)
    return beat_align_score(mb, db, SIGMA, "music"), beat_align_score(mb, db, SIGMA, "dance")


def half_beat_shift(features, kp, fps=30.0):
    from train.evaluation.metrics import music_beats

    mb = music_beats(features, fps)
    period = float(np.median(np.diff(mb))) if len(mb) > 1 else 0.5
    return np.roll(kp, int(round(period * fps / 2)), axis=0)


def window_embeddings(gen, clips):
    """Style embeddings of consecutive 4 s windows of each clip -> (embeddings, style labels)."""
    from generator.style import normalized_clip
    import torch

    embs, labels = [], []
    for c in clips:
        x = normalized_clip(c.poses, 30.0)
        starts = range(0, len(x) - gen.cfg.window + 1, gen.cfg.window)
        batch = torch.from_numpy(np.stack([x[s : s + gen.cfg.window] for s in starts])).float()
        with torch.inference_mode():
            embs.append(gen.model.style_producer(batch)[0].numpy())
        labels += [c.style] * len(batch)
    return np.concatenate(embs), np.asarray(labels)


def knn_accuracy(gen, train_clips, val_clips, k=5) -> float:
    from sklearn.neighbors import KNeighborsClassifier

    xt, yt = window_embeddings(gen, train_clips)
    xv, yv = window_embeddings(gen, val_clips)
    return float((KNeighborsClassifier(k).fit(xt, yt).predict(xv) == yv).mean())


def silhouette(gen, clips) -> float:
    """Mean silhouette of held-out window embeddings by style (1 = tight, far-apart clusters;
    0 = overlapping); kNN saturates at 100 % long before this does."""
    from sklearn.metrics import silhouette_score

    x, y = window_embeddings(gen, clips)
    return float(silhouette_score(x, y))


def embedding_report(args) -> None:
    """kNN accuracy of style embeddings of held-out clips of a real data set, for a model
    trained on it (and its no-contrastive ablation)."""
    if not Path(args.data).exists():
        print(f"skipped: no {args.source} data at {args.data}")
        return
    import torch

    torch.set_num_threads(args.threads)
    from generator.sampling import DanceGenerator
    from train.generator_training.trainer import load_clips

    train_clips, val_clips = load_clips(args.data, args.source)
    print(
        f"{args.source}: {len(train_clips)} training and {len(val_clips)} held-out dances, "
        f"styles {', '.join(sorted({c.style for c in train_clips}))}"
    )
    for name, path in (("model", args.weights), ("no contrastive", args.ablation)):
        if path is None and name != "model":
            continue
        gen = DanceGenerator.from_pretrained(path)
        for k in (1, 5):
            print(
                f"kNN({k}) style-embedding accuracy, {name:<15} {100 * knn_accuracy(gen, train_clips, val_clips, k):5.1f}%"
                "  held-out 4 s windows"
            )
        print(f"silhouette of held-out embeddings, {name:<15} {silhouette(gen, val_clips):6.3f}")


def speed_plot(path, clip, gens: dict, seconds: float = 10.0) -> None:
    """Body speed (mean joint speed) over time: ground truth vs each generator, music beats as lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from train.evaluation.metrics import motion_speed, music_beats

    n = int(seconds * 30)
    beats = music_beats(clip.features)
    fig, axs = plt.subplots(len(gens), 1, figsize=(12, 2.5 * len(gens)), squeeze=False)
    for ax, (name, gen) in zip(axs[:, 0], gens.items()):
        kp = gen.generate(clip.features, style=clip.style, seed=0).keypoints[:n]
        t = np.arange(len(kp)) / 30
        ax.plot(t, motion_speed(clip.poses.keypoints[:n]), label="ground truth", alpha=0.6)
        ax.plot(t, motion_speed(kp), label=name)
        for b in beats[beats < seconds]:
            ax.axvline(b, color="k", lw=0.5, alpha=0.4)
        ax.legend(loc="upper right")
        ax.set_ylabel("heights / s")
    axs[-1, 0].set_xlabel(f"seconds ({clip.style}, held-out song {clip.song}; vertical lines: music beats)")
    fig.tight_layout()
    fig.savefig(path, dpi=70)
    print(f"speed plot: {path}")


REPO = Path(__file__).resolve().parents[1]
REAL_SONGS = REPO.parent / "shared" / "data" / "music"


def real_song_report(args) -> None:
    """Whole-body motion on real songs never trained on, per song and style, against the
    rule choreographies of the same songs (train.evaluation.motion_report)."""
    from generator import load_music, music_features
    from generator.sampling import DanceGenerator
    from train.evaluation.motion_report import RATIO_KEYS, fit_judge, format_table, motion_plot, song_rows
    from train.data.synthetic.choreography import choreograph

    songs = sorted(Path(args.real_songs).glob("*.ogg"))
    if not songs:
        print(f"skipped: no real songs in {args.real_songs}")
        return
    gen = DanceGenerator.from_pretrained(args.weights)
    judge = fit_judge(args.judge_data) if args.judge_data and (Path(args.judge_data) / "index.json").is_file() else None
    rows, apart = [], []
    for path in songs:
        feats = music_features(load_music(path))
        rows += song_rows(gen, feats, path.stem, gen.styles, seeds=2, judge=judge)
        apart += [(style, *seed_distances(gen, feats, style)) for style in gen.styles]
        if args.motion_plot and path == songs[0]:
            style = gen.styles[0]
            motion_plot(
                args.motion_plot,
                feats,
                gen.generate(feats, style=style, seed=0).keypoints,
                choreograph(feats, style, seed=0).keypoints,
                f"{path.stem}, {style}",
            )
    print(f"generator {gen.source}; real songs of {args.real_songs} (never trained on); rule = mean of 2 dancers")
    print(format_table(rows))
    gen_rows = [r for r in rows if r.who == "generated"]
    print("\nper style, mean over songs (generated; ratios to the rule choreographies):")
    for style in gen.styles:
        rs = [r for r in gen_rows if r.style == style]
        rule = [r for r in rows if r.who == "rule" and r.style == style]
        ratio = {k: np.mean([r.ratios[k] for r in rs]) for k in RATIO_KEYS}
        acc = f"{np.mean([r.judged == style for r in rs]):.0%}" if judge else "n/a"
        if judge:  # the same judge on the rule dances of these songs
            verdicts = [v for r in rule for v in r.judged.split("/")]
            acc += f" (rule dances {np.mean([v == style for v in verdicts]):.0%})"
        print(
            f"  {style:8s} BAS music {np.mean([r.bas_music for r in rs]):.2f} (rule {np.mean([r.bas_music for r in rule]):.2f}, "
            f"control {np.mean([r.ctl_music for r in rs]):.2f}) | hip range x {ratio['hip_range_x']:.2f}x "
            f"y {ratio['hip_range_y']:.2f}x, hip speed {ratio['hip_speed']:.2f}x, ankle speed {ratio['ankle_speed']:.2f}x, "
            f"joint speed {ratio['joint_speed']:.2f}x | bone CV median {np.median([r.bone_cv_median for r in rs]):.3f} "
            f"worst {max(r.bone_cv_worst for r in rs):.3f} | judge {acc}"
        )
    print("\nsame music, two seeds, mean pose distance in body heights (mean over songs):")
    for style in gen.styles:
        d = np.mean([a[1:] for a in apart if a[0] == style], axis=0)
        print(
            f"  {style:8s} generated seeds 0 / 2 {d[0]:.3f} (same side leads), 0 / 1 {d[1]:.3f} (mirror image) | "
            f"rule dancers 0 / 1 {d[2]:.3f}"
        )


def seed_distances(gen, feats, style) -> tuple[float, float, float]:
    """How far apart two dances of the same music and style are (mean joint distance in body
    heights): the generator's seeds 0 / 2 and 0 / 1, and two rule choreographers."""
    from train.data.synthetic.choreography import choreograph

    kp = [gen.generate(feats, style=style, seed=s).keypoints for s in (0, 2, 1)]
    rule = [choreograph(feats, style, seed=s).keypoints for s in (0, 1)]
    far = lambda a, b: float(np.abs(normed(a) - normed(b)).mean())  # noqa: E731
    return far(kp[0], kp[1]), far(kp[0], kp[2]), far(*rule)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--real-songs",
        default=None,
        metavar="DIR",
        help=f"measure whole-body motion on the real songs (.ogg) of DIR instead (e.g. {REAL_SONGS})",
    )
    p.add_argument(
        "--judge-data",
        default=None,
        metavar="DIR",
        help="data set whose training dances train the independent style judge (real-song mode)",
    )
    p.add_argument("--motion-plot", metavar="PNG", help="real-song mode: hip/wrist/ankle speed plot of the first song")
    p.add_argument("--data", default="/work/data/synth")
    p.add_argument("--weights", default=None, help="generator file (default: the shipped one)")
    p.add_argument("--ablation", default=None, help="a generator trained with --no-contrastive")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument(
        "--source",
        default="synthetic",
        choices=("synthetic", "ballroom", "aist", "openpose"),
        help="data set kind; other than synthetic, only the style-embedding kNN is measured "
        "(their beats and styles have no ground truth to judge against)",
    )
    p.add_argument(
        "--speed-plot",
        metavar="PNG",
        help="also plot the body speed of a generated and the "
        "ground-truth dance of the first held-out song, with its music beats",
    )
    p.add_argument("--compare", metavar="W", help="a second generator drawn in the speed plot")
    args = p.parse_args()
    if args.real_songs:
        import torch

        torch.set_num_threads(args.threads)
        real_song_report(args)
        return
    if args.source != "synthetic":
        embedding_report(args)
        return
    if not (Path(args.data) / "index.json").is_file():
        print(f"skipped: no synthetic set at {args.data}")
        return
    import torch

    torch.set_num_threads(args.threads)
    from generator.sampling import DanceGenerator
    from train.data.datasets import load_synthetic

    gen = DanceGenerator.from_pretrained(args.weights)
    train_clips, val_clips = load_synthetic(args.data, "train"), load_synthetic(args.data, "val")
    styles = gen.styles

    from train.evaluation.motion_report import motion_classifier, motion_statistics

    judge = motion_classifier(train_clips)  # independent: ground-truth training dances only

    def judged(kp):  # majority over windows
        votes = list(judge.predict(motion_statistics(kp)))
        return max(set(votes), key=votes.count), votes

    if args.speed_plot:
        label = lambda w: f"{Path(w).parent.name}/{Path(w).name}"  # noqa: E731
        gens = {label(args.compare): DanceGenerator.from_pretrained(args.compare)} if args.compare else {}
        gens[label(args.weights) if args.weights else "shipped default"] = gen
        speed_plot(args.speed_plot, sorted(val_clips, key=lambda c: (c.song, c.style != styles[0]))[0], gens)
    songs = sorted({c.song for c in val_clips})
    res = {k: [] for k in ("gen_bas_m", "gen_bas_d", "gt_bas_m", "gt_bas_d", "ctl_bas_m", "ctl_bas_d")}
    dance_ok, win_ok, win_n, gt_ok, d_style, d_seed, d_seed_side = 0, 0, 0, 0, [], [], []
    for song in songs:
        clips = {c.style: c for c in val_clips if c.song == song}
        feats = next(iter(clips.values())).features
        generated = {}
        for style in styles:
            kp = gen.generate(feats, style=style, seed=0).keypoints
            generated[style] = kp
            m, d = beat_scores(feats, kp)
            res["gen_bas_m"].append(m), res["gen_bas_d"].append(d)
            m, d = beat_scores(feats, half_beat_shift(feats, kp))
            res["ctl_bas_m"].append(m), res["ctl_bas_d"].append(d)
            pred, votes = judged(kp)
            dance_ok += pred == style
            win_ok += sum(v == style for v in votes)
            win_n += len(votes)
            other = gen.generate(feats, style=style, seed=1).keypoints  # an odd seed: the mirror image
            d_seed.append(np.abs(normed(kp) - normed(other)).mean())
            same_side = gen.generate(feats, style=style, seed=2).keypoints
            d_seed_side.append(np.abs(normed(kp) - normed(same_side)).mean())
            if style in clips:
                gt = clips[style].poses.keypoints
                m, d = beat_scores(feats, gt)
                res["gt_bas_m"].append(m), res["gt_bas_d"].append(d)
                gt_ok += judged(gt)[0] == style
        for i, a in enumerate(styles):
            for b in styles[i + 1 :]:
                d_style.append(np.abs(normed(generated[a]) - normed(generated[b])).mean())
    n = len(songs) * len(styles)
    mean = {k: float(np.nanmean(v)) for k, v in res.items()}
    rows = [
        (
            f"BAS over music beats (sigma {SIGMA} s)",
            f"{mean['gen_bas_m']:.3f}",
            f"ground truth {mean['gt_bas_m']:.3f}, "
            f"ratio {mean['gen_bas_m'] / mean['gt_bas_m']:.0%}; half-beat-shifted control {mean['ctl_bas_m']:.3f}",
        ),
        (
            f"BAS over dance beats (sigma {SIGMA} s)",
            f"{mean['gen_bas_d']:.3f}",
            f"ground truth {mean['gt_bas_d']:.3f}, "
            f"ratio {mean['gen_bas_d'] / mean['gt_bas_d']:.0%}; half-beat-shifted control {mean['ctl_bas_d']:.3f}",
        ),
        (
            "style accuracy, generated dances",
            f"{dance_ok / n:.0%}",
            f"{dance_ok}/{n} dances; {win_ok / win_n:.0%} of "
            f"{win_n} 4 s windows; the classifier on ground-truth val dances: {gt_ok}/{len(val_clips)}",
        ),
        ("pose distance, same music other style", f"{np.mean(d_style):.3f}", "body heights, mean |a - b| per joint"),
        (
            "pose distance, same style seeds 0 / 1",
            f"{np.mean(d_seed):.3f}",
            "body heights (seed 1 dances the mirror image)",
        ),
        ("pose distance, same style seeds 0 / 2", f"{np.mean(d_seed_side):.3f}", "body heights (the same side leads)"),
        ("kNN(5) style-embedding accuracy", f"{knn_accuracy(gen, train_clips, val_clips):.1%}", "held-out 4 s windows"),
        ("silhouette of style embeddings", f"{silhouette(gen, val_clips):.3f}", "held-out 4 s windows, by style"),
    ]
    if args.ablation:
        abl = DanceGenerator.from_pretrained(args.ablation)
        rows.append(
            ("  kNN(5), trained without contrastive loss", f"{knn_accuracy(abl, train_clips, val_clips):.1%}", "")
        )
        rows.append(("  silhouette, without contrastive loss", f"{silhouette(abl, val_clips):.3f}", ""))
    print(f"generator {gen.source}; {len(songs)} held-out songs x {len(styles)} styles")
    width = max(len(r[0]) for r in rows)
    for name, value, note in rows:
        print(f"{name:<{width}}  {value:>7}  {note}")


def normed(kp: np.ndarray) -> np.ndarray:
    from train.evaluation.metrics import normalized_keypoints

    return normalized_keypoints(kp)


if __name__ == "__main__":
    main()
