"""How the generator moves beside real dancers.

    python benchmarks/real_motion.py [--data ../shared/data] [--weights PATH] [--styles a,b]
        [--seconds 30] [--quick] [--plot OUT.png] [--json OUT.json]

Prints three tables (the measures and rules: train/evaluation/motion_judge.py; the units: motion-check's,
body heights and seconds):

1. real sources, one row per source and style: the held-out ballroom sequences on their own
   music (with BAS and the half-beat control), CMU modern, AIST++ and G1 clips; medians over clips;
2. generated: every style the generator knows on each song of ``DATA/music`` (its first
   ``--seconds``, seed 0), with ratios to the style's real reference; ballroom styles also on
   each held-out sequence's own music, beside that sequence;
3. a pass/fail verdict per style.

``--plot``: the whole-body speed over time of the first style on the first song and of a real
dancer (a held-out sequence of that dance, or an AIST++ clip), music beats as grey lines.
Without ``DATA`` it says so and exits 0.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from generator.contract.constants import FPS  # noqa: E402
from train.evaluation.motion_judge import (  # noqa: E402
    aggregate,
    dance_stats,
    generated_table,
    is_ballroom,
    judge,
    judge_style,
    jsonable,
    ratios,
    real_table,
    reference_for,
    summary_table,
)

PLOT_SECONDS = 20.0


def music_segment(path, start_s: float, seconds: float | None):
    """Music features of ``seconds`` of the song at ``path`` from ``start_s`` (to its end for None)."""
    from generator.music import load_music
    from train.data.real_motion import music_segment as segment

    return segment(load_music(path), start_s, seconds)


def real_clips(data: Path, quick: bool, log) -> list[dict]:
    """Every real clip projected from the front (30 fps, 256 px), measured; the held-out
    ballroom sequences with their own music's features."""
    from train.data.real_motion import HELD_OUT_BALLROOM, load_ballroom_motion, project, real_motion_library

    out = []
    if (data / "dance_with_music").is_dir():
        seqs = load_ballroom_motion(data / "dance_with_music", names=list(HELD_OUT_BALLROOM))
        if quick:  # one sequence a dance
            seqs = [m for i, m in enumerate(seqs) if m.style not in {s.style for s in seqs[:i]}]
        for m in seqs:
            poses = project(m, 0.0, FPS)
            feats = music_segment(m.music, m.music_offset_s, len(poses) / FPS) if m.music else None
            n = min(len(poses), len(feats)) if feats is not None else len(poses)
            poses = poses.slice(0, n)
            feats = None if feats is None else feats[:n]
            out.append(
                {
                    "name": m.name,
                    "source": m.source,
                    "style": m.style,
                    "held_out": True,
                    "poses": poses,
                    "features": feats,
                    **dance_stats(poses, feats),
                }
            )
    sources = [s for s in ("cmu", "aistpp", "g1") if (data / "real_motion").is_dir()]
    if sources:
        clips = real_motion_library(data, sources=sources)
        if quick:  # three clips per (source, style)
            seen: dict = {}
            clips = [
                m
                for m in clips
                if seen.setdefault((m.source, m.style), []).append(m) or len(seen[(m.source, m.style)]) <= 3
            ]
        for m in clips:
            poses = project(m, 0.0, FPS)
            out.append(
                {
                    "name": m.name,
                    "source": m.source,
                    "style": m.style,
                    "held_out": False,
                    "poses": poses,
                    "features": None,
                    **dance_stats(poses),
                }
            )
    log(f"{len(out)} real clips measured")
    return out


def group_keys(real: list[dict]) -> list[tuple[str, str]]:
    order = {"ballroom": 0, "cmu": 1, "aistpp": 2, "g1": 3}
    return sorted({(r["source"], r["style"]) for r in real}, key=lambda k: (order.get(k[0], 9), k[1]))


def real_groups(real: list[dict]) -> list[tuple[str, dict]]:
    keys = group_keys(real)
    return [
        (
            f"{src} {style}" + (" (held out)" if src == "ballroom" else ""),
            aggregate([r for r in real if (r["source"], r["style"]) == (src, style)]),
        )
        for src, style in keys
    ]


def generated_rows(gen, styles, songs, seconds: float, real: list[dict], log) -> tuple[list[dict], list[dict], dict]:
    """(rows on the songs, rows on the held-out ballroom sequences' own music, references)."""
    refs = {s: reference_for(s, real) for s in styles}
    song_feats = {}
    for p in songs:
        f = music_segment(p, 0.0, seconds)
        if f is not None:
            song_feats[p.stem] = f
    rows, own = [], []
    for style in styles:
        for song, feats in song_feats.items():
            poses = gen.generate(feats, style=style, seed=0)
            st = dance_stats(poses, feats)
            rows.append(
                {
                    "style": style,
                    "music": song,
                    **st,
                    "ratios": ratios(st, refs[style]),
                    "verdict": judge(st, refs[style]),
                    "poses": poses,
                    "features": feats,
                }
            )
        if is_ballroom(style):
            for r in real:
                if r["source"] != "ballroom" or r["style"] != style or r["features"] is None:
                    continue
                poses = gen.generate(r["features"], style=style, seed=0)
                st = dance_stats(poses, r["features"])
                ref = reference_for(style, [r])  # that sequence alone
                ref.name = f"{r['name']} (own music)"
                own.append(
                    {
                        "style": style,
                        "music": r["name"].split("/")[-1] + " own",
                        **st,
                        "ratios": ratios(st, ref),
                        "verdict": judge(st, ref),
                        "reference": ref,
                        "poses": poses,
                        "features": r["features"],
                    }
                )
        log(f"generated {style}")
    return rows, own, refs


JUDGE_VIEWS = (0.0, -30.0, 30.0)


def fit_style_judge(data: Path, styles: list[str], quick: bool, log):
    """The independent judge (train.evaluation.style_judge), trained on real dancers only: every clip of
    the library except the held-out ballroom sequences, seen from JUDGE_VIEWS, labelled by
    its style. Styles the library lacks are not judged."""
    from train.data.real_motion import HELD_OUT_BALLROOM, project, real_motion_library
    from train.evaluation.style_judge import StyleJudge, StyleJudgeConfig

    clips = [m for m in real_motion_library(data) if m.name.split("/")[-1] not in HELD_OUT_BALLROOM]
    dances, labels = [], []
    for m in clips:
        for yaw in JUDGE_VIEWS[:1] if quick else JUDGE_VIEWS:
            dances.append(project(m, yaw, FPS).keypoints)
            labels.append(m.style)
    judge = StyleJudge.fit(dances, labels, StyleJudgeConfig(steps=150 if quick else 400, seed=0), log=None)
    log(f"style judge trained on {len(dances)} real clips ({', '.join(judge.styles)})")
    return judge


def speed_plot(path: Path, gen_row: dict, real_row: dict | None) -> None:
    """Two panels: body speed (body heights/s) over the first PLOT_SECONDS, beats as lines."""
    import cv2
    from train.evaluation.metrics import body_speed, music_beats
    from train.evaluation.plots import PALETTE, Axes, save_png

    n = int(PLOT_SECONDS * FPS)
    panels = [(f"generated {gen_row['style']} on {gen_row['music']}", gen_row["poses"], gen_row["features"])]
    if real_row is not None:
        panels.append(
            (
                f"real {real_row['name']}" + ("" if real_row["features"] is not None else " (no music)"),
                real_row["poses"],
                real_row["features"],
            )
        )
    curves = [body_speed(p.keypoints[:n], p.confidence[:n]) for _, p, _ in panels]
    span = min(PLOT_SECONDS, max(len(c) + 1 for c in curves) / FPS)
    images = []
    for (title, _, feats), c in zip(panels, curves):
        # each panel its own scale (the beat grid is what is read here); the median says how much
        top = max(1e-3, float(np.percentile(c, 99.5))) * 1.1
        ax = Axes(
            (0, span),
            (0, top),
            size=(1000, 300),
            title=f"{title}: whole-body speed, median {np.median(c):.3f} body heights/s",
            xlabel="seconds (grey: music beats)",
            ylabel="body heights / s",
        )
        if feats is not None:
            for b in music_beats(feats[:n], FPS):
                x, _ = ax.px(b, 0)
                cv2.line(ax.img, (x, ax.t + 1), (x, ax.h - ax.b - 1), (170, 170, 170), 1)
        t = (np.arange(len(c)) + 1.0) / FPS  # the speed between frames t and t+1
        ax.line(t, np.minimum(c, top), PALETTE[0], "body speed")
        images.append(ax.img)
    save_png(path, np.concatenate(images, 0))


def main(argv=None) -> int:
    root = Path(__file__).resolve().parent.parent
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default=str(root.parent / "shared" / "data"), help="the shared data root")
    ap.add_argument("--weights", default=None, help="generator file (default: the shipped one)")
    ap.add_argument("--styles", default=None, help="comma-separated styles (default: every style it knows)")
    ap.add_argument("--seconds", type=float, default=30.0, help="first seconds of each song")
    ap.add_argument("--quick", action="store_true", help="fewer items: one song, 10 s, fewer real clips")
    ap.add_argument("--plot", default=None, help="speed-over-time PNG")
    ap.add_argument("--json", default=None, help="write every figure to this JSON file")
    args = ap.parse_args(argv)
    data = Path(args.data)
    if not data.is_dir() or not ((data / "dance_with_music").is_dir() or (data / "real_motion").is_dir()):
        print(f"(real-motion benchmark skipped: no real data under {data})")
        return 0
    t0 = time.time()
    log = lambda s: print(f"[{time.time() - t0:5.1f} s] {s}", file=sys.stderr, flush=True)  # noqa: E731

    import torch

    torch.set_num_threads(1)
    from generator import DanceGenerator

    gen = DanceGenerator.from_pretrained(args.weights)
    styles = gen.styles if not args.styles else [s.strip() for s in args.styles.split(",") if s.strip()]
    unknown = [s for s in styles if s not in gen.styles]
    if unknown:
        ap.error(f"the generator knows {', '.join(gen.styles)}, not {', '.join(unknown)}")
    seconds = min(args.seconds, 10.0) if args.quick else args.seconds
    songs = sorted((data / "music").glob("*.ogg"))[: 1 if args.quick else None]

    real = real_clips(data, args.quick, log)
    groups = real_groups(real)
    rows, own, refs = generated_rows(gen, styles, songs, seconds, real, log)
    judge_net = fit_style_judge(data, styles, args.quick, log)
    for r in rows + own:
        r["judged"] = judge_net.predict(r["poses"]) if r["style"] in judge_net.styles else None
    for r in real:
        if r["held_out"]:
            r["judged"] = judge_net.predict(r["poses"])
    results = [judge_style(s, [r for r in rows + own if r["style"] == s], refs[s]) for s in styles]

    print("Real dancers (front view; medians over clips; speeds in body heights/s; BAS vs half-beat control):")
    print(real_table(groups))
    print(
        f"\nGenerated ({Path(gen.source).name}, seed 0, first {seconds:g} s of each song; "
        f"x = ratio to the style's real reference):"
    )
    print(generated_table(rows) if rows else "(no songs)")
    if own:
        print("\nBallroom styles on each held-out sequence's own music, beside that sequence:")
        print(generated_table(own))
    for s in styles:
        r = refs[s]
        print(
            f"  reference of {s}: {r.name}: "
            + ", ".join(f"{k} {v:.3f}" for k, v in r.mean.items())
            + f", skating {r.skating:.2f}"
            + (f" (n={r.n})" if r.n else "")
        )
    print(
        "\nEach style beside the real clips it was taught from (median over generated items / median over "
        "that style's real clips, held-out ballroom for ballroom styles):"
    )
    for st in styles:
        mine = aggregate([r for r in rows + own if r["style"] == st])
        theirs = aggregate([r for r in real if r["style"] == st and (r["held_out"] or not is_ballroom(st))])
        if theirs.get("hip") is None or not np.isfinite(theirs.get("hip", np.nan)):
            continue
        print(
            f"  {st:<9}"
            + "  ".join(
                f"{k} {mine[k]:.3f}/{theirs[k]:.3f} = {mine[k] / max(theirs[k], 1e-9):.2f}x"
                for k in ("hip", "wrists", "ankles", "spread")
            )
            + f"  skating {mine['skating']:.2f} vs {theirs['skating']:.2f}"
            + f"  feet lifted (p90) {mine['lift']:.3f} vs {theirs['lift']:.3f}"
        )
    print("\nThe independent style judge (trained on real dancers only) names the generated dances:")
    for st in styles:
        named = [r["judged"] for r in rows + own if r["style"] == st and r.get("judged")]
        if named:
            print(
                f"  {st:<9}{sum(n == st for n in named)}/{len(named)} named {st}"
                + ("" if all(n == st for n in named) else f" (else {', '.join(sorted({n for n in named if n != st}))})")
            )
    held = [r for r in real if r.get("judged")]
    if held:
        print(f"  (held-out real ballroom: {sum(r['judged'] == r['style'] for r in held)}/{len(held)} named right)")
    print("\nVerdict per style (rules: train/evaluation/motion_judge.py):")
    print(summary_table(results))
    print("\nThe same rules on the real groups themselves (each against its style's reference; a check of the rules):")
    for (name, agg), (src, style) in zip(groups, group_keys(real)):
        print(f"  {name:<28}{judge(agg, reference_for(style, real)).summary()}")

    if args.plot and rows:
        first = rows[0]
        if is_ballroom(first["style"]):
            real_row = next((r for r in real if r["source"] == "ballroom" and r["style"] == first["style"]), None)
        else:
            real_row = next(
                (r for r in real if r["source"] == "aistpp" and r["style"] == "hiphop"),
                next((r for r in real if r["source"] == "aistpp"), None),
            )
        speed_plot(Path(args.plot), first, real_row)
        print(f"\nplot: {args.plot}")
    if args.json:
        drop = ("poses", "features")
        doc = {
            "config": {
                "data": str(data),
                "weights": gen.source,
                "styles": styles,
                "seconds": seconds,
                "quick": args.quick,
                "songs": [p.stem for p in songs],
            },
            "real_clips": [{k: v for k, v in r.items() if k not in drop} for r in real],
            "real_groups": [{"group": g, **a} for g, a in groups],
            "generated": [{k: v for k, v in r.items() if k not in drop} for r in rows],
            "own_music": [{k: v for k, v in r.items() if k not in drop} for r in own],
            "references": refs,
            "summary": results,
        }
        Path(args.json).write_text(json.dumps(jsonable(doc), indent=1))
        print(f"json: {args.json}")
    log("done")
    return 0


if __name__ == "__main__":
    sys.exit(main())
