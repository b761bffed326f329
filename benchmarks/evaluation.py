"""Time of evaluating one model: the goal is under 5 minutes for 20 songs of 30 s on 2 cores.

    python benchmarks/evaluation.py --data /work/data/synth --generator W.safetensors [--judge J]

The held-out dances of the set are repeated (with their own music) until there are
``--songs`` of them, each cut to 30 s; then one method is scored with every Table 1 column
(beats, BAS, intensity, judge embeddings and accuracy, style FID, diversity from
``--diversity-poses`` initial poses on 5 songs, FID_k). The style judge is trained first
(or loaded with --judge) and timed apart: it is trained once per data set, not per model.
Prints wall and CPU seconds.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from train.evaluation.evaluate import (  # noqa: E402
    EvalConfig,
    EvalData,
    Pair,
    RealDances,
    judge_for,
    load_data,
    load_generator,
    reference_stats,
    score_method,
)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="/work/data/synth")
    ap.add_argument("--generator", default=None, help="generator file (default: score the real dances)")
    ap.add_argument("--judge", default=None)
    ap.add_argument("--songs", type=int, default=20)
    ap.add_argument("--diversity-poses", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    if not Path(args.data).exists():
        print(f"skipped: {args.data} not found")
        return 0
    torch.set_num_threads(args.threads)
    cfg = EvalConfig(songs=None, seconds=30.0, diversity_poses=args.diversity_poses)
    data = load_data(args.data, cfg, log=lambda m: None)
    test = [
        Pair(f"{p.song}#{k}", p.style, p.features, p.keypoints)
        for k in range(-(-args.songs // len(data.test)))
        for p in data.test
    ][: args.songs]
    data = EvalData(data.name, data.styles, data.train, test, data.source)
    t0, c0 = time.perf_counter(), time.process_time()
    judge = judge_for(data, cfg, args.judge, log=lambda m: None)
    ref = reference_stats(data, judge, cfg)
    t1, c1 = time.perf_counter(), time.process_time()
    method = RealDances(test) if args.generator is None else load_generator(args.generator, "Ours", data.styles)
    score_method(method, data, judge, ref, cfg, log=lambda m: None)
    t2, c2 = time.perf_counter(), time.process_time()
    seconds = sum(len(p.features) for p in test) / 30.0
    print(
        f"| step | wall s | CPU s |\n|---|---|---|\n| style judge + references ({len(data.train)} dances) "
        f"| {t1 - t0:.1f} | {c1 - c0:.1f} |\n| score {method.name} on {len(test)} songs ({seconds:.0f} s of "
        f"music) + diversity 5 x {args.diversity_poses} | {t2 - t1:.1f} | {c2 - c1:.1f} |"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
