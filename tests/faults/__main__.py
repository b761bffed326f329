"""The fault harness: plant each fault of ``tests.faults.catalogue`` from outside the code, one
at a time, run the tests meant to catch it, and print a caught / missed table.

    python -m tests.faults                      # every fault (about 10 min on 2 cores)
    python -m tests.faults --only "frozen dance" --only "no audio"
    python -m tests.faults --baseline           # first check that each selection passes unplanted
    python -m tests.faults --list

A fault counts as caught when at least one of its tests fails (or errors) with it planted; a
run that aborts (a crash, a collection error, a timeout) is shown as such, not as caught.
Exit status 0 when every fault is caught.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import time
from pathlib import Path

from tests.faults.catalogue import FAULTS

ROOT = Path(__file__).resolve().parents[2]
SITE = Path(__file__).resolve().parent / "site"
FAILED = re.compile(r"^(FAILED|ERROR) (\S+)", re.M)


def run_selection(tests: tuple[str, ...], fault: str | None, timeout: float) -> tuple[str, str, float]:
    """(outcome, first failing test, seconds) of one pytest run of ``tests`` with ``fault`` planted."""
    env = dict(
        os.environ,
        OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"),
        PYTHONPATH=os.pathsep.join([str(SITE), str(ROOT), os.environ.get("PYTHONPATH", "")]),
    )
    env.pop("DANCE2VIDEO_FAULT", None)
    if fault:
        env["DANCE2VIDEO_FAULT"] = fault
    cmd = [
        sys.executable,
        "-m",
        "pytest",
        "-p",
        "tests.faults.plugin",
        "-q",
        "-x",
        "-rfE",
        "-p",
        "no:cacheprovider",
        *tests,
    ]
    start = time.monotonic()
    try:
        proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return "timeout", "", time.monotonic() - start
    seconds = time.monotonic() - start
    failed = FAILED.findall(proc.stdout)
    first = failed[0][1] if failed else ""
    if proc.returncode == 0:
        return "passed", "", seconds
    if proc.returncode == 1 and failed:
        return "failed", first, seconds
    tail = (proc.stdout + proc.stderr).strip().splitlines()[-1:] or [""]
    return f"aborted (exit {proc.returncode})", first or tail[0][:60], seconds


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tests.faults", description=__doc__.split("\n\n")[0])
    p.add_argument("--only", action="append", metavar="FAULT", help="run this fault only (repeatable)")
    p.add_argument("--baseline", action="store_true", help="first run each selection with no fault planted")
    p.add_argument("--list", action="store_true", help="list the faults and their tests")
    p.add_argument("--timeout", type=float, default=600.0, help="seconds a fault's run may take (default 600)")
    args = p.parse_args(argv)
    names = args.only or list(FAULTS)
    unknown = [n for n in names if n not in FAULTS]
    if unknown:
        p.error(f"unknown fault(s) {unknown}; see --list")
    if args.list:
        for name in names:
            print(f"{name}: {FAULTS[name].seen} -> {' '.join(FAULTS[name].tests)}")
        return 0
    if args.baseline:
        for tests in dict.fromkeys(FAULTS[n].tests for n in names):
            outcome, first, seconds = run_selection(tests, None, args.timeout)
            print(f"baseline {' '.join(tests)}: {outcome} {first} ({seconds:.0f} s)", flush=True)
            if outcome != "passed":
                print("a selection fails with no fault planted: fix that first", file=sys.stderr)
                return 1
    rows = []
    width = max(len(n) for n in names)
    print(f"{'fault':<{width}}  {'result':<8}  {'s':>5}  caught by", flush=True)
    for name in names:
        outcome, first, seconds = run_selection(FAULTS[name].tests, name, args.timeout)
        result = "caught" if outcome == "failed" else "missed" if outcome == "passed" else outcome
        rows.append((name, result))
        print(f"{name:<{width}}  {result:<8}  {seconds:5.0f}  {first}", flush=True)
    caught = sum(r == "caught" for _, r in rows)
    print(f"\n{caught}/{len(rows)} caught")
    return 0 if caught == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
