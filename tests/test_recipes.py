"""Recipes (recipes/*.toml): each one runs, every stage, at a tiny scale (a step on tiny data), so
a recipe cannot rot; a recipe sets settings, a flag given overrides it, an unknown key is one line
naming the file and the key."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import torch
from renderer_fixtures import make_dancer_folder

from train.run import recipes
from train.cli import main

TINY_RENDERER = ["--size", "64", "--steps", "1", "--max-minutes", "0", "--threads", "1"]
TINY_GENERATOR = ["--steps", "1", "--batch-size", "2", "--threads", "1"]


@pytest.fixture(autouse=True)
def keep_threads():
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def dancer(tmp_path_factory) -> Path:
    return make_dancer_folder(tmp_path_factory.mktemp("recipes") / "dancer", n=16, size=64)


@pytest.fixture(scope="module")
def dance_set(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("recipes") / "synth"
    assert main(["synth", "--out", str(folder), "--songs", "2", "--seconds", "12", "--dancer-frames", "0"]) == 0
    return folder


def settings(command: str) -> dict:
    from generator.contract import cli as cliutil
    from train.cli import COMMANDS

    args = cliutil.build_parser("dance2video-train", "", COMMANDS).parse_args([command, "--data", "d", "-o", "o"])
    return args.settings


def last_step(run: Path) -> int:
    with open(run / "log.csv") as f:
        return int(list(csv.DictReader(f))[-1]["step"])


def test_every_recipe_is_read_and_names_its_data_and_cost():
    names = recipes.recipe_names()
    assert {"default-generator", "default-dancer", "paper", "person-quick", "person-quality"} <= set(names)
    for name in names:
        command = "renderer" if name in ("default-dancer", "person-quick", "person-quality") else "generator"
        r = recipes.load(name, command, settings(command))
        assert r.data and all(d.get("build") for d in r.data.values()), name
        assert all(stage.get("dataset") in r.data for stage in r.stages), name


def test_an_unknown_key_is_one_line_naming_the_file_and_the_key(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('command = "renderer"\n[[stage]]\nsteps = 2\nlambda_sharpness = 1.0\n')
    assert main(["renderer", "--data", str(tmp_path), "-o", str(tmp_path / "run"), "--recipe", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(bad) in err and "lambda_sharpness" in err
    bad.write_text('command = "renderer"\n[[stage]]\nsteps = "many"\n')
    assert main(["renderer", "--data", str(tmp_path), "-o", str(tmp_path / "run"), "--recipe", str(bad)]) == 2
    assert "steps must be an integer" in capsys.readouterr().err
    assert main(["generator", "--data", str(tmp_path), "-o", str(tmp_path / "run"), "--recipe", "person-quick"]) == 2
    assert "dance2video-train renderer" in capsys.readouterr().err
    assert main(["renderer", "--data", str(tmp_path), "-o", str(tmp_path / "run"), "--recipe", "default-dancer"]) == 2
    assert "--stage" in capsys.readouterr().err
    assert main(["renderer", "--data", str(tmp_path), "-o", str(tmp_path / "run"), "--recipe", "no-such"]) == 2
    assert "person-quick" in capsys.readouterr().err  # the names to choose from
    assert not (tmp_path / "run").exists()


def test_a_flag_given_overrides_the_recipe_and_the_weights_name_the_recipe(dancer, tmp_path):
    recipe = tmp_path / "mine.toml"
    recipe.write_text(
        'command = "renderer"\n[[stage]]\nsteps = 3\nno_gan = true\nfigure_ssim_weight = 7.0\nngf = 4\nngf_local = 4\n'
    )
    run = tmp_path / "run"
    assert main(["renderer", "--data", str(dancer), "-o", str(run), "--recipe", str(recipe), *TINY_RENDERER]) == 0
    config = json.loads((run / "config.json").read_text())
    assert last_step(run) == 1 and config["train"]["steps"] == 1  # the flag
    assert config["train"]["losses"]["figure_ssim_weight"] == 7.0 and not config["train"]["losses"]["gan"]
    assert config["renderer"]["net"]["ngf"] == 4  # the recipe
    from generator.contract.weights import load_weights

    _, _, extra = load_weights(run / "renderer.safetensors", "renderer")
    assert extra["training"]["recipe"]["name"] == "mine" and len(extra["training"]["recipe"]["sha256"]) == 64


def test_the_dancer_recipes_run_every_stage_at_a_tiny_scale(dancer, tmp_path, capsys, monkeypatch):
    import train.run.loop as loop

    monkeypatch.setattr(loop, "PROGRESS_INTERVAL", 0.0)  # a line each step instead of every 4 s
    out = tmp_path / "default-dancer"
    n = len(recipes.load("default-dancer", "renderer", settings("renderer")).stages)
    for stage in range(1, n + 1):
        assert (
            main(
                [
                    "renderer",
                    "--data",
                    str(dancer),
                    "-o",
                    str(out),
                    "--recipe",
                    "default-dancer",
                    "--stage",
                    str(stage),
                    *TINY_RENDERER,
                ]
            )
            == 0
        ), stage
    assert (out / "fast.safetensors").is_file() and (out / "default.safetensors").is_file()
    net = json.loads((out / f"stage{n}" / "config.json").read_text())["renderer"]["net"]
    assert (net["composite"], net["fine_skip"], net["input_rank"], net["texture_channels"]) == (True, True, 8, 4)
    # person-quick fine-tunes the shipped dancer: here the tiny rebuild of it stands in
    quick = tmp_path / "quick"
    assert (
        main(
            [
                "renderer",
                "--data",
                str(dancer),
                "-o",
                str(quick),
                "--recipe",
                "person-quick",
                "--init",
                str(out / "default.safetensors"),
                *TINY_RENDERER,
            ]
        )
        == 0
    )
    assert json.loads((quick / "config.json").read_text())["train"]["budget_clock"] == "cpu"
    # `... --recipe person-quick 2> log`: the training says how far it is, off a terminal too
    assert any(ln.startswith("renderer: step") for ln in capsys.readouterr().err.splitlines())
    quality = tmp_path / "quality"
    assert (
        main(["renderer", "--data", str(dancer), "-o", str(quality), "--recipe", "person-quality", *TINY_RENDERER]) == 0
    )
    assert json.loads((quality / "config.json").read_text())["renderer"]["net"]["ngf"] == 24


def test_the_generator_recipes_run_every_stage_at_a_tiny_scale(dance_set, tmp_path):
    from generator.sampling import DEFAULT_WEIGHTS

    out = tmp_path / "default-generator"
    # stage 1 starts from the earlier default (kept in git history): the shipped file stands in
    for stage, extra in ((1, ["--init", str(DEFAULT_WEIGHTS)]), (2, []), (3, []), (4, [])):
        assert (
            main(
                [
                    "generator",
                    "--data",
                    str(dance_set),
                    "-o",
                    str(out),
                    "--recipe",
                    "default-generator",
                    "--stage",
                    str(stage),
                    *TINY_GENERATOR,
                    *extra,
                ]
            )
            == 0
        ), stage
    from generator.contract.weights import load_weights

    _, config, extra = load_weights(out / "default.safetensors", "generator")
    assert config["lambda_spread"] == 16.0 and config["lambda_feet"] == 10.0
    assert extra["recipe"]["stage"] == 4 and extra["train_config"]["seed"] == 13
    paper = tmp_path / "paper"
    assert main(["generator", "--data", str(dance_set), "-o", str(paper), "--recipe", "paper", *TINY_GENERATOR]) == 0
    _, config, _ = load_weights(paper / "paper.safetensors", "generator")
    assert not config["residual_init"] and config["lambda_velocity"] == 0.0
