"""Pick how a renderer runs on this machine by timing the choices, not by reading CPU flags.

A network of 8-16-channel convs is memory-bound: bf16 can be slower than fp32 even on an
AMX Xeon, and NCHW against channels_last differs from CPU to CPU. Likewise one chain on two
intra-op threads was measured 13x slower than on one thread on a busy 2-core box, while two
streams of one thread each were faster than either. So on first use ``tuned_plan`` times a few
frames of each candidate:

- precision x layout: fp32 / bf16 x NCHW / channels_last, one chain on one thread;
- execution, with the winner: one chain on 1 or on all threads, or one stream per thread.

The winner is kept in a small JSON file under the user cache folder
(``$XDG_CACHE_HOME/dance2video/autotune.json``), one entry per CPU model, thread count,
torch version and weights file (by content), so later runs start at once. An unreadable or
unwritable cache only means measuring again.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
import torch

CACHE_VERSION = 1
MAX_ENTRIES = 64  # the oldest entries go first (tests make many throw-away weights files)
WARM_FRAMES = 2  # the first frames of a candidate pay for oneDNN's primitive set-up
TIMED_FRAMES = 5
ROUNDS = 2  # candidates are timed in turn, twice: a burst of other work hits all of them


@dataclass
class Plan:
    """How to run: autocast precision, memory layout, intra-op threads of a lone chain, and the
    number of parallel streams for a dance long enough to cut. ``fps`` holds what was measured."""

    precision: str = "fp32"
    channels_last: bool = True
    chain_threads: int = 1
    streams: int = 1
    fps: dict = field(default_factory=dict)
    source: str = "fixed"  # "measured", "cache" or "fixed" (nothing was left to measure)

    @property
    def layout(self) -> str:
        return "channels_last" if self.channels_last else "NCHW"

    def reason(self) -> str:
        """One line: what was chosen, and the measured frames per second behind it."""
        measured = ", ".join(f"{k} {v:.1f}" for k, v in self.fps.items())
        how = {"measured": "measured now", "cache": "measured earlier (cached)", "fixed": "not measured"}[self.source]
        return (
            f"{self.precision} {self.layout}, lone chain on {self.chain_threads} thread(s), "
            f"{self.streams} stream(s); {how}" + (f": fps {measured}" if measured else "")
        )

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("source")
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Plan":
        plan = cls(
            str(d["precision"]),
            bool(d["channels_last"]),
            int(d["chain_threads"]),
            int(d["streams"]),
            {str(k): float(v) for k, v in dict(d["fps"]).items()},
            "cache",
        )
        if plan.precision not in ("fp32", "bf16", "fp16") or plan.chain_threads < 1 or plan.streams < 1:
            raise ValueError("bad plan")
        return plan


# --- the cache ---------------------------------------------------------------------------------


def cache_file() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "dance2video" / "autotune.json"


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def file_digest(path: str | os.PathLike) -> str | None:
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:20]
    except OSError:
        return None


def cache_key(weights_digest: str, device: str, precision: str, threads: int) -> str:
    cpu = cpu_model() if device == "cpu" else torch.cuda.get_device_name()
    return "|".join([cpu, f"{threads} threads", f"torch {torch.__version__}", device, precision, weights_digest])


def _read_cache(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
        if isinstance(data, dict) and data.get("version") == CACHE_VERSION and isinstance(data.get("plans"), dict):
            return data
    except (OSError, ValueError):
        pass
    return {"version": CACHE_VERSION, "plans": {}}


def load_plan(key: str, path: Path | None = None) -> Plan | None:
    entry = _read_cache(path or cache_file())["plans"].get(key)
    try:
        return Plan.from_dict(entry) if isinstance(entry, dict) else None
    except (KeyError, TypeError, ValueError):
        return None


def save_plan(key: str, plan: Plan, path: Path | None = None) -> bool:
    """Add the plan to the cache (written atomically); False when the folder is unwritable."""
    path = path or cache_file()
    data = _read_cache(path)
    plans = data["plans"]
    plans.pop(key, None)
    plans[key] = plan.to_dict()
    while len(plans) > MAX_ENTRIES:
        plans.pop(next(iter(plans)))
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".autotune.", suffix=".json", dir=path.parent)
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=1)
        os.replace(tmp, path)
        return True
    except OSError:
        return False


# --- measuring ---------------------------------------------------------------------------------


def time_chain(run: Callable[[], Iterable], fastest: bool = True) -> float:
    """Frames per second of ``run()`` (an iterator of frames) after its warm-up frames: from the
    fastest frame (other work on the machine only ever adds time, so the fastest frame is the
    candidate's own speed), or from the wall time of all of them (``fastest=False``)."""
    times, t0 = [], time.perf_counter()
    for k, _ in enumerate(run()):
        t1 = time.perf_counter()
        if k >= WARM_FRAMES:
            times.append(t1 - t0)
        t0 = t1
    if not times:
        return 0.0
    return 1.0 / max(min(times), 1e-9) if fastest else len(times) / max(sum(times), 1e-9)


def time_streams(run: Callable[[], Iterable], streams: int, frames: int) -> float:
    """Frames per second of ``streams`` threads running ``run()`` at once, one intra-op thread each."""
    barrier = threading.Barrier(streams + 1)
    done: list[float] = []
    failures: list[BaseException] = []

    def work() -> None:
        try:
            it = iter(run())
            for _ in range(WARM_FRAMES):
                next(it)
            barrier.wait()
            for _ in it:
                pass
            done.append(time.perf_counter())
        except BaseException as err:  # re-raised by the caller
            failures.append(err)
            barrier.abort()

    threads_before = torch.get_num_threads()
    torch.set_num_threads(1)
    workers = [threading.Thread(target=work, daemon=True) for _ in range(streams)]
    try:
        for w in workers:
            w.start()
        try:
            barrier.wait()
        except threading.BrokenBarrierError:
            pass
        t0 = time.perf_counter()
        for w in workers:
            w.join()
    finally:
        torch.set_num_threads(threads_before)
    if failures:
        raise failures[0]
    return streams * (frames - WARM_FRAMES) / max(max(done) - t0, 1e-9)


def measure(
    configure: Callable[[str, bool], None], chain: Callable[[int], Iterable], precisions: Iterable[str], threads: int
) -> Plan:
    """Time every precision x layout on one chain of one thread, then the execution choices
    with the winner. ``configure(precision, channels_last)`` sets the renderer up;
    ``chain(n)`` iterates n frames of one chain (each from the one before). Candidates are
    timed in turn, ``ROUNDS`` times, and each keeps its best round."""
    frames = WARM_FRAMES + TIMED_FRAMES
    threads_before = torch.get_num_threads()

    def best_of(candidates: dict) -> dict:
        best: dict = {}
        for r in range(ROUNDS):
            for name, run in candidates.items():
                if r and best[name] < 0.5 * max(best.values()):
                    continue  # far behind after a round: not worth the time again
                best[name] = max(best.get(name, 0.0), run())
        return best

    def on_threads(n: int, run: Callable[[], float]) -> Callable[[], float]:
        def timed() -> float:
            torch.set_num_threads(n)
            return run()

        return timed

    def layout(p: str, cl: bool) -> Callable[[], float]:
        def timed() -> float:
            configure(p, cl)
            return time_chain(lambda: chain(frames))

        return timed

    try:
        torch.set_num_threads(1)
        kinds = best_of({(p, cl): layout(p, cl) for p in precisions for cl in (True, False)})
        precision, channels_last = max(kinds, key=kinds.get)
        configure(precision, channels_last)
        fps = {f"{p} {'channels_last' if cl else 'NCHW'}": round(v, 1) for (p, cl), v in kinds.items()}
        streams = chain_threads = 1
        if threads > 1:
            # Whole-run throughput here: what matters is how the threads share the cores.
            runs = best_of(
                {
                    (1, 1): on_threads(1, lambda: time_chain(lambda: chain(frames), False)),
                    (threads, 1): on_threads(threads, lambda: time_chain(lambda: chain(frames), False)),
                    (1, threads): on_threads(1, lambda: time_streams(lambda: chain(frames), threads, frames)),
                }
            )
            fps.update(
                {
                    "chain on 1 thread": round(runs[(1, 1)], 1),
                    f"chain on {threads} threads": round(runs[(threads, 1)], 1),
                    f"{threads} streams": round(runs[(1, threads)], 1),
                }
            )
            # Streams win near-ties and a wide chain must win clearly: with another job on a
            # core, a stream only slows down while a chain's OpenMP team waits on a preempted thread.
            streams = threads if runs[(1, threads)] >= 0.97 * max(runs.values()) else 1
            chain_threads = threads if runs[(threads, 1)] > 1.15 * runs[(1, 1)] else 1
    finally:
        torch.set_num_threads(threads_before)
    return Plan(precision, channels_last, chain_threads, streams, fps, "measured")


def measurement_poses(size: int, n: int):
    """A standing figure waving its arms, in a size x size frame (what is timed is the network,
    but the label maps should look like the ones it was trained on)."""
    from generator.contract.poses import PoseSequence
    from generator.contract.skeleton import J, N_JOINTS, STANDING_POSE

    kp = np.zeros((n, N_JOINTS, 2), np.float32)
    for name, (x, y) in STANDING_POSE.items():
        kp[:, J[name]] = (0.15 * size + 0.7 * size * x, 0.2 * size + 0.7 * size * y)
    wave = 0.1 * size * np.sin(np.arange(n) / 2.0)
    for name in ("r_wrist", "r_hand", "l_wrist", "l_hand"):
        kp[:, J[name], 1] -= wave
    return PoseSequence(kp, np.ones((n, N_JOINTS), np.float32), 30.0, (size, size))
