"""Weights files: safetensors with the config in the metadata; clear errors for bad files."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from safetensors.torch import save_file

from generator.contract.errors import InputError
from generator.contract.weights import FORMAT_VERSION, load_into, load_weights, read_metadata, save_weights


@dataclasses.dataclass
class TinyConfig:
    width: int = 4
    name: str = "tiny"


def tiny_model(cfg: TinyConfig):
    return torch.nn.Sequential(torch.nn.Linear(3, cfg.width), torch.nn.ReLU(), torch.nn.Linear(cfg.width, 2))


def test_round_trip_rebuilds_the_model(tmp_path):
    torch.manual_seed(0)
    cfg = TinyConfig(width=5)
    model = tiny_model(cfg)
    path = tmp_path / "m.safetensors"
    save_weights(path, model.state_dict(), "tiny", dataclasses.asdict(cfg), extra={"styles": ["a", "b"]})
    tensors, config, extra = load_weights(path, "tiny")
    assert config == {"width": 5, "name": "tiny"} and extra == {"styles": ["a", "b"]}
    rebuilt = tiny_model(TinyConfig(**config))
    load_into(rebuilt, tensors, path)
    x = torch.randn(7, 3)
    assert torch.equal(rebuilt(x), model(x))
    assert read_metadata(path)["format_version"] == str(FORMAT_VERSION)


def test_half_precision_shipping(tmp_path):
    model = tiny_model(TinyConfig())
    path = tmp_path / "h.safetensors"
    save_weights(path, model.state_dict(), "tiny", {}, dtype=torch.float16)
    tensors, _, _ = load_weights(path, "tiny")
    w = model.state_dict()["0.weight"]
    assert tensors["0.weight"].dtype == torch.float32
    assert torch.allclose(tensors["0.weight"], w, atol=1e-3)
    assert path.stat().st_size < 200 + 2 * sum(t.numel() for t in model.state_dict().values()) + 400


def test_clear_errors(tmp_path):
    model = tiny_model(TinyConfig())
    good = tmp_path / "good.safetensors"
    save_weights(good, model.state_dict(), "tiny", {})
    truncated = tmp_path / "truncated.safetensors"
    truncated.write_bytes(good.read_bytes()[:-40])
    foreign = tmp_path / "foreign.safetensors"
    save_file({"w": torch.zeros(2)}, str(foreign), metadata={"format": "pt"})
    text = tmp_path / "text.safetensors"
    text.write_text("these are not weights\n")
    future = tmp_path / "future.safetensors"
    save_file(
        {"w": torch.zeros(2)},
        str(future),
        metadata={"format": "dance2video", "format_version": "99", "kind": "tiny", "config": "{}"},
    )
    cases = [
        (good, "renderer", "holds a 'tiny' model, expected a 'renderer'"),
        (truncated, "tiny", "truncated|not a readable"),
        (foreign, "tiny", "not a dance2video weights file"),
        (text, "tiny", "not a readable safetensors"),
        (future, "tiny", "version '99' is not supported"),
        (tmp_path / "absent.safetensors", "tiny", "not found"),
    ]
    for path, kind, problem in cases:
        with pytest.raises(InputError, match=problem) as err:
            load_weights(path, kind)
        assert str(err.value).startswith(str(path) + ": ") and "\n" not in str(err.value)


def test_load_into_names_mismatches(tmp_path):
    small = tiny_model(TinyConfig(width=4))
    big = tiny_model(TinyConfig(width=6))
    path = tmp_path / "w.safetensors"
    with pytest.raises(InputError, match="0.weight has shape"):
        load_into(big, small.state_dict(), path)
    with pytest.raises(InputError, match="missing"):
        load_into(big, {}, path)


def test_save_is_atomic(tmp_path):
    path = tmp_path / "w.safetensors"
    path.write_bytes(b"previous")
    with pytest.raises(Exception):
        save_weights(path, {"w": "not a tensor"}, "tiny", {})
    assert path.read_bytes() == b"previous" and [p.name for p in tmp_path.iterdir()] == ["w.safetensors"]
