"""Renderer speed at 256x256: frames per second for fp32 / bf16 x NCHW / channels_last, the
generator's GMACs per frame and the achieved GFLOP/s, against the plain way (fp32, NCHW, eager,
batch 1), and how close bf16 frames are to fp32 ones (PSNR); what ``--precision auto``
chooses here and why (``renderer.autotune`` measured afresh), against the best fixed choice;
and a short song (4 s) through ``Renderer.render``: the old way (one chain on all intra-op
threads), one chain on one thread, and the measured plan, optionally beside busy loops.

    python benchmarks/renderer_speed.py [--weights W.safetensors] [--frames 60] [--threads 2]
    python benchmarks/renderer_speed.py --short-only --busy 1      # the short song with another job running

Frames are made one by one as ``Renderer.render`` makes them (each from the previous one), so
the numbers are per-frame latency, not batch throughput. Also times a few alternative widths
(--sweep) to show why the default architecture was chosen.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from renderer.networks import RendererNetConfig, build_net, count_macs, net_input  # noqa: E402
from renderer.chain import SplitChain, run_chain  # noqa: E402
from renderer.render import Renderer, cpu_has_fast_bf16  # noqa: E402
from renderer import autotune  # noqa: E402

SWEEP = {
    "ngf16 k7 (pix2pixHD-like)": dict(ngf=16, outer_kernel=7),
    "ngf16 k3": dict(ngf=16, outer_kernel=3),
    "ngf8 k7": dict(ngf=8, outer_kernel=7),
    "ngf8 k5 (default)": dict(ngf=8, outer_kernel=5),
    "ngf8 k5 resize-up": dict(ngf=8, outer_kernel=5, upsample="resize"),
    "ngf8 k3": dict(ngf=8, outer_kernel=3),
}


def time_frames(
    net, cfg: RendererNetConfig, size: int, frames: int, channels_last: bool, dtype, mode: str = "rgb", bank=None
) -> tuple[float, list]:
    """Median seconds per frame of the sequential (temporal) loop; also the frames made."""
    net = net.to(memory_format=torch.channels_last if channels_last else torch.contiguous_format)
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    labels = dance_labels(frames + 3, size, mode, bank)
    times, outs, prev = [], [], None
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=dtype == torch.bfloat16):
        for t in range(frames + 3):
            t0 = time.perf_counter()
            out = net(net_input(labels[t].contiguous(memory_format=fmt), prev, cfg)).float()
            times.append(time.perf_counter() - t0)
            prev = out
            outs.append(out)
    return statistics.median(times[3:]), outs[3:]


def time_split_chain(r: Renderer, size: int, frames: int) -> tuple[float, list]:
    """Seconds per frame of ``renderer.chain`` (labels drawn beforehand, as in ``time_frames``)."""
    labels = [
        lab.contiguous(memory_format=torch.channels_last)
        for lab in dance_labels(frames + 3, size, r.config.label_mode, r.bank)
    ]
    chain = SplitChain(r.net, r.config.net)
    run_chain(chain, labels.__getitem__, 3, True, torch.inference_mode).close()  # warm up
    t0 = time.perf_counter()
    outs = list(run_chain(chain, labels.__getitem__, frames + 3, True, torch.inference_mode))
    return (time.perf_counter() - t0) / (frames + 3), outs[3:]


def dance_labels(n: int, size: int, mode: str, bank=None) -> torch.Tensor:
    """Label maps of a real (synthetic-world) dance, so bf16-vs-fp32 is judged in distribution
    (with the dancer's exemplar bank, each also carries its warped exemplar)."""
    from benchmarks.renderer_quality import dances
    from renderer.labelmap import label_map

    seq = dances("ava", 1, n / 30 + 1, 7, size)[0]
    out = []
    for t in range(n):
        lab = label_map(seq.keypoints[t], seq.confidence[t], (size, size), mode)
        if bank is not None:
            lab = np.concatenate([lab, bank.warp(seq.keypoints[t], seq.confidence[t])])
        out.append(torch.from_numpy(lab)[None])
    return torch.stack(out)


def stream_table(r: Renderer, size: int, frames: int, threads: int) -> None:
    """Whole-dance throughput of Renderer.render (labels drawn, frames to uint8 included)."""
    from benchmarks.renderer_quality import dances

    seq = r.normalize_poses(dances("ava", 1, frames / 30 + 1, 7, size)[0])
    seq = seq.replace(keypoints=seq.keypoints[:frames], confidence=seq.confidence[:frames])
    print(f"\n| Renderer.render, {frames} frames | threads | fps |\n|---|---|---|")
    with torch.inference_mode():
        t0 = time.perf_counter()
        n = sum(1 for _ in r._render_span(seq, 0, frames, True))
        print(
            f"| one chain, frame by frame on {threads} intra-op threads | {threads} | "
            f"{n / (time.perf_counter() - t0):.1f} |",
            flush=True,
        )
    chain = "split over 2 threads" if r._split_chain() is not None else "frame by frame"
    for name, kw in (
        (f"one chain ({chain}: `streams=1`)", dict(streams=1)),
        (f"{threads} streams x 1 thread", dict(streams=threads)),
    ):
        t0 = time.perf_counter()
        n = sum(1 for _ in r.render(seq, **kw))
        print(f"| {name} | {threads} | {n / (time.perf_counter() - t0):.1f} |", flush=True)
    # The alternative: both chains as one batch of 2 on all threads (no worker threads).
    cfg = r.config.net
    lab = torch.stack([r.label(seq.keypoints[t], seq.confidence[t], seq.size)[0] for t in range(2)])
    lab = lab.contiguous(memory_format=torch.channels_last)
    prev = None
    with torch.inference_mode():
        t0 = time.perf_counter()
        for _ in range(frames // 2):
            prev = r.net(net_input(lab, prev, cfg))
    print(f"| two chains as one batch of 2 (network only) | {threads} | {frames / (time.perf_counter() - t0):.1f} |")


def short_song_table(weights, size: int, threads: int, seconds: float = 4.0) -> None:
    """A short song through ``Renderer.render`` (labels, network, uint8 frames), three ways."""
    from benchmarks.renderer_quality import dances

    frames = int(seconds * 30)
    r = Renderer.from_pretrained(weights, device="cpu", precision="auto")
    seq = r.normalize_poses(dances("ava", 1, seconds + 1, 7, size)[0]).slice(0, frames)
    plan = r.tune()
    print(f"\n| {seconds:.0f} s song ({frames} frames) through Renderer.render | fps |\n|---|---|")
    old = r.plan
    for name, p in (
        (
            f"old way: one chain on {threads} intra-op threads",
            autotune.Plan(plan.precision, plan.channels_last, threads, 1),
        ),
        ("one chain on 1 thread", autotune.Plan(plan.precision, plan.channels_last, 1, 1)),
        (f"auto ({plan.streams} stream(s), lone chain on {plan.chain_threads} thread(s))", old),
    ):
        r.plan = p
        torch.set_num_threads(threads)
        list(r.render(seq.slice(0, 8)))  # warm up
        # The old way can crawl on a busy box: a second of its frames tells its speed.
        part = seq.slice(0, 30) if p.chain_threads > 1 else seq
        t0 = time.perf_counter()
        n = sum(1 for _ in r.render(part))
        print(f"| {name} | {n / (time.perf_counter() - t0):.1f} |", flush=True)
    r.plan = old


def auto_report(weights, fixed: dict) -> None:
    """What auto picks, measured now (a fresh cache), against the fixed choices timed above."""
    with tempfile.TemporaryDirectory() as cache:
        before = os.environ.get("XDG_CACHE_HOME")
        os.environ["XDG_CACHE_HOME"] = cache
        try:
            t0 = time.perf_counter()
            plan = Renderer.from_pretrained(weights, device="cpu", precision="auto").tune()
            took = time.perf_counter() - t0
        finally:
            if before is None:
                os.environ.pop("XDG_CACHE_HOME")
            else:
                os.environ["XDG_CACHE_HOME"] = before
    pick = f"{plan.precision} {plan.layout}"
    best = max(fixed, key=fixed.get)
    ratio = fixed[pick] / fixed[best]
    print(f"\nauto here: {plan.reason()} (first-use measurement {took:.1f} s, then cached in {autotune.cache_file()})")
    print(
        f"auto's pick {pick} runs {fixed[pick]:.1f} fps in the table above; the best fixed choice {best} "
        f"{fixed[best]:.1f} fps: auto at {100 * ratio:.1f} % ({'within' if ratio >= 0.97 else 'NOT within'} 3 %)"
    )


def busy_loops(n: int) -> list:
    return [subprocess.Popen([sys.executable, "-c", "while 1: pass"]) for _ in range(n)]


def label_ms(r: Renderer, size: int, n: int = 60) -> float:
    """Milliseconds to draw one label map of the renderer's mode (one thread, numpy/OpenCV)."""
    from benchmarks.renderer_quality import dances

    seq = r.normalize_poses(dances("ava", 1, n / 30 + 1, 7, size)[0])
    t0 = time.perf_counter()
    for t in range(n):
        r.label(seq.keypoints[t], seq.confidence[t], seq.size)
    return 1000 * (time.perf_counter() - t0) / n


def psnr(a: list, b: list) -> float:
    mse = float(np.mean([((x - y) ** 2).mean().item() for x, y in zip(a, b)])) / 4  # [-1,1] -> [0,1]
    return 10 * np.log10(1 / max(mse, 1e-12))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--weights", help="renderer weights (default: the shipped dancer)")
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument(
        "--streams",
        action="store_true",
        help="also time Renderer.render end to end: one chain, parallel streams, and two chains batched",
    )
    p.add_argument("--sweep", action="store_true", help="also time other generator widths (fp32 channels_last)")
    p.add_argument("--short-only", action="store_true", help="only the short-song table")
    p.add_argument("--busy", type=int, default=0, help="busy loops (other CPU jobs) beside the short-song table")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"CPU {autotune.cpu_model()}, {os.cpu_count()} CPUs, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}")
    if args.short_only:
        loops = busy_loops(args.busy)
        try:
            print(f"{args.busy} busy loop(s) running beside" if args.busy else "no busy loop beside")
            short_song_table(args.weights, args.size, args.threads)
        finally:
            for proc in loops:
                proc.kill()
                proc.wait()
        return 0
    r = Renderer.from_pretrained(args.weights, device="cpu", precision="fp32")
    cfg, net = r.config.net, r.net
    macs = count_macs(net, torch.zeros(1, cfg.input_channels, args.size, args.size))
    print(
        f"CPU capability {torch.backends.cpu.get_cpu_capability()}, fast bf16 (AMX/AVX512-BF16): "
        f"{cpu_has_fast_bf16()}, threads {args.threads}, torch {torch.__version__}"
    )
    print(
        f"generator: {sum(p.numel() for p in net.parameters()) / 1e6:.2f} M parameters, "
        f"{macs / 1e9:.3f} GMAC per {args.size}x{args.size} frame, label mode {r.config.label_mode!r} "
        f"({label_ms(r, args.size):.2f} ms/frame to draw), composite {cfg.composite}\n"
    )
    print("| precision | layout | ms/frame | fps | GFLOP/s | PSNR vs fp32 (dB) |\n|---|---|---|---|---|---|")
    ref = None
    fixed = {}
    for dtype, name in ((torch.float32, "fp32"), (torch.bfloat16, "bf16")):
        for cl in (False, True):
            dt, outs = time_frames(net, cfg, args.size, args.frames, cl, dtype, r.config.label_mode, r.bank)
            fixed[f"{name} {'channels_last' if cl else 'NCHW'}"] = 1 / dt
            if ref is None:
                ref = outs
            q = "reference" if outs is ref else (f"{psnr(outs, ref):.1f}" if psnr(outs, ref) < 99 else "identical")
            plain = " (plain way)" if dtype == torch.float32 and not cl else ""
            print(
                f"| {name} | {'channels_last' if cl else 'NCHW'}{plain} | {1000 * dt:.1f} | {1 / dt:.1f} | "
                f"{2 * macs / dt / 1e9:.1f} | {q} |",
                flush=True,
            )
        if dtype == torch.float32 and args.threads >= 2 and SplitChain.supports(cfg):
            dt, outs = time_split_chain(r, args.size, args.frames)
            used = "`render` uses it for streams=1" if SplitChain.pays_off(cfg) else "`render` does not use it here"
            print(
                f"| fp32 | channels_last, split chain on 2 threads ({used}) | {1000 * dt:.1f} | "
                f"{1 / dt:.1f} | {2 * macs / dt / 1e9:.1f} | {psnr(outs, ref):.1f} |",
                flush=True,
            )
    auto_report(args.weights, fixed)
    if args.streams:
        stream_table(r, args.size, max(args.frames, 240), args.threads)
    loops = busy_loops(args.busy)
    try:
        short_song_table(args.weights, args.size, args.threads)
    finally:
        for proc in loops:
            proc.kill()
            proc.wait()
    if args.sweep:
        print(
            "\n| generator (4 downs, 3 blocks, cap 128) | GMAC | ms/frame (fp32 channels_last) | fps | GFLOP/s |"
            "\n|---|---|---|---|---|"
        )
        for label, kw in SWEEP.items():
            c = RendererNetConfig(**kw)
            n = build_net(c).eval()
            m = count_macs(n, torch.zeros(1, c.input_channels, args.size, args.size))
            dt, _ = time_frames(n, c, args.size, max(10, args.frames // 2), True, torch.float32)
            print(f"| {label} | {m / 1e9:.3f} | {1000 * dt:.1f} | {1 / dt:.1f} | {2 * m / dt / 1e9:.1f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
