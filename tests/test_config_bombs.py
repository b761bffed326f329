"""Config bombs inside weights files are refused, checked in a child process under a memory
cap: with the config checks bypassed (one or all of them) the child runs out of its cap or
time and this test fails, where loading in the test process would take the machine, and the
whole test run, down with it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
MEMORY_CAP = 4 << 30  # address space of the child: torch itself needs ~1 GB of it
CHILD = r"""
import json, resource, sys
resource.setrlimit(resource.RLIMIT_AS, (int(sys.argv[1]), int(sys.argv[1])))
from generator.contract.errors import InputError
for kind, path in json.loads(sys.argv[2]):
    try:
        if kind == "renderer":
            from renderer.render import Renderer
            Renderer.from_pretrained(path, device="cpu", precision="fp32")
        else:
            from generator.sampling import DanceGenerator
            DanceGenerator.from_pretrained(path)
        outcome = "loaded"
    except InputError:
        outcome = "refused"
    except (MemoryError, RuntimeError, ValueError, TypeError, OverflowError) as err:
        outcome = f"crashed: {type(err).__name__}"
    print(json.dumps([path, outcome]), flush=True)
"""


def test_config_bombs_are_refused_within_a_memory_cap(tmp_path):
    import hostile_inputs as hostile
    from generator.contract.weights import load_weights, save_weights

    bombs = []
    for k, (name, config) in enumerate(hostile.renderer_config_bombs()):
        path = tmp_path / f"renderer{k}.safetensors"
        save_weights(path, {"w": torch.zeros(2)}, "renderer", config)
        bombs.append(("renderer", str(path)))
    tensors, config, extra = load_weights(ROOT / "generator/weights/default.safetensors", "generator")
    for k, (name, change) in enumerate(hostile.generator_config_bombs()):
        path = tmp_path / f"generator{k}.safetensors"
        save_weights(path, tensors, "generator", dict(config, **change), extra=extra)
        bombs.append(("generator", str(path)))
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (env.get("PYTHONPATH"), str(ROOT)) if p)
    try:
        proc = subprocess.run(
            [sys.executable, "-c", CHILD, str(MEMORY_CAP), json.dumps(bombs)],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
            timeout=180,
        )
    except subprocess.TimeoutExpired:
        pytest.fail("loading the config bombs ran past 180 s: a bomb got past the checks")
    outcomes = dict(json.loads(line) for line in proc.stdout.splitlines() if line.startswith("["))
    wrong = {
        Path(p).name: outcomes.get(p, "not reached (the child died)") for _, p in bombs if outcomes.get(p) != "refused"
    }
    assert not wrong and proc.returncode == 0, f"config bombs not refused: {wrong} {proc.stderr[-300:]}"
