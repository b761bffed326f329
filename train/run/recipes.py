"""Recipes: a whole training configuration in one TOML file (``recipes/NAME.toml``).

A recipe names its data (how to build it with the project's own commands), the stages it
runs, each stage's settings, the seeds and what it cost on which machine. A stage's settings
are the training command's option names, underscored (``lambda_style = 3`` is
``--lambda-style 3``), including the settings that live only in recipes (the command's
``--help`` shows the everyday flags; ``recipes/README.md`` lists the rest).

``dance2video-train generator|renderer --recipe NAME|FILE [--stage N] ...`` runs one stage: the
dataclass defaults, then the recipe's values, then the flags given on the command line, each
overriding the one before. A recipe of several stages trains stage N in ``RUN_DIR/stageN``; a
stage whose ``init`` is ``"stageK"`` starts from ``RUN_DIR/stageK``'s weights, ``"shipped"``
is the package's own file, and other relative paths are relative to ``RUN_DIR``. A key a
recipe does not know is a one-line error naming the file and the key.
"""

from __future__ import annotations

import argparse
import hashlib
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from generator.contract.errors import InputError

RECIPES_DIR = Path(__file__).resolve().parents[2] / "recipes"
RECIPE_KEYS = ("command", "about", "output", "cost", "data", "stage")  # a recipe's top-level keys
STAGE_NOTES = ("about", "dataset", "cost")  # what a stage says about itself (not settings)
DATA_KEYS = ("about", "build", "use")  # a data set: what it is, the command that builds it, the folder
RUN_ONLY = ("help", "data", "output", "out", "resume", "overwrite", "recipe", "stage", "settings", "func")
PATH_SETTINGS = ("init", "export", "export_fp16", "vgg_weights")  # resolved against the run folder


@dataclass(frozen=True)
class Setting:
    """One setting a stage may hold: its type (a list of them when ``many``), default, choices."""

    kind: type
    default: Any
    many: bool = False
    choices: tuple | None = None
    help: str = ""
    flag: str | None = None  # the command-line flag, when there is one


@dataclass(frozen=True)
class Recipe:
    name: str
    path: Path
    command: str
    stages: list[dict]
    data: dict
    sha256: str

    def stamp(self, stage: int) -> dict:
        """What a weights file records of the recipe that made it."""
        return {"name": self.name, "sha256": self.sha256, "stage": stage}


def _setting(action: argparse.Action) -> Setting:
    if isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction, argparse.BooleanOptionalAction)):
        kind = bool
    else:
        kind = action.type if action.type in (int, float) else str
    flag = next((s for s in action.option_strings if s.startswith("--")), None)
    return Setting(
        kind,
        action.default,
        action.nargs in ("+", "*"),
        tuple(action.choices) if action.choices else None,
        action.help or "",
        flag,
    )


def add_recipe_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--recipe",
        metavar="NAME|FILE",
        help="train as a recipe says (recipes/NAME.toml or a .toml file); flags given here override it",
    )
    p.add_argument(
        "--stage",
        type=int,
        metavar="N",
        help="the stage of a recipe of several (trained in RUN_DIR/stageN; run them in order)",
    )


def capture_settings(p: argparse.ArgumentParser, recipe_only: argparse.ArgumentParser) -> None:
    """Call after the flags are added: every setting (``p``'s flags and ``recipe_only``'s, a parser
    that is never shown) goes into one table with its default, and the flags' defaults become
    None, so that a flag given can be told from one left out."""
    table = {}
    for parser, shown in ((recipe_only, False), (p, True)):
        for action in parser._actions:
            if action.dest in RUN_ONLY or action.dest == argparse.SUPPRESS:
                continue
            s = _setting(action)
            table[action.dest] = s if shown else Setting(s.kind, s.default, s.many, s.choices, s.help)
            if shown:
                p.set_defaults(**{action.dest: None})
    p.set_defaults(settings=table)


def recipe_names() -> list[str]:
    return sorted(f.stem for f in RECIPES_DIR.glob("*.toml"))


def find(name: str) -> Path:
    path = Path(name)
    if path.suffix == ".toml" or path.parent != Path("."):
        if not path.is_file():
            raise InputError(path, "recipe file not found")
        return path
    path = RECIPES_DIR / f"{name}.toml"
    if not path.is_file():
        raise InputError(None, f"no recipe {name!r}: choose one of {', '.join(recipe_names())} or give a .toml file")
    return path


def _check_value(path: Path, key: str, s: Setting, v) -> Any:
    def bad(what: str):
        raise InputError(path, f"{key} must be {what}, got {v!r:.60}")

    def one(x):
        if s.kind is bool:
            if not isinstance(x, bool):
                bad("true or false")
        elif s.kind is int:
            if not isinstance(x, int) or isinstance(x, bool):
                bad("an integer")
        elif s.kind is float:
            if not isinstance(x, (int, float)) or isinstance(x, bool):
                bad("a number")
            x = float(x)
        elif not isinstance(x, str):
            bad("a string")
        if s.choices is not None and x not in s.choices:
            bad(f"one of {', '.join(map(str, s.choices))}")
        return x

    if s.many:
        if not isinstance(v, list):
            bad("a list")
        return [one(x) for x in v]
    return one(v)


def load(name: str, command: str, settings: dict[str, Setting]) -> Recipe:
    """Read and check a recipe for ``command``: every key known and of its setting's type."""
    path = find(name)
    try:
        raw = path.read_bytes()
        doc = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise InputError(path, f"not a TOML recipe ({err})") from None
    for key in doc:
        if key not in RECIPE_KEYS:
            raise InputError(path, f"unknown key {key!r} (a recipe holds {', '.join(RECIPE_KEYS)})")
    if doc.get("command") != command:
        raise InputError(
            path,
            f"is a recipe for {doc.get('command')!r}: run it with dance2video-train "
            f"{doc.get('command')} (this is {command})",
        )
    stages = doc.get("stage")
    if not isinstance(stages, list) or not stages or not all(isinstance(st, dict) for st in stages):
        raise InputError(path, "needs at least one [[stage]] table")
    data = doc.get("data", {})
    if not isinstance(data, dict) or not all(isinstance(d, dict) for d in data.values()):
        raise InputError(path, "data must hold one [data.NAME] table a data set")
    for name, d in data.items():
        for key in d:
            if key not in DATA_KEYS:
                raise InputError(path, f"unknown key 'data.{name}.{key}' (a data set holds {', '.join(DATA_KEYS)})")
    checked = []
    for n, stage in enumerate(stages, 1):
        values = {}
        for key, v in stage.items():
            where = f"stage {n}: {key}" if len(stages) > 1 else key
            if key == "dataset" and v not in data:
                raise InputError(
                    path, f"{where}: no data set {v!r} (the recipe's [data.NAME] tables: {', '.join(data) or 'none'})"
                )
            if key in STAGE_NOTES:
                values[key] = v
            elif key in RUN_ONLY:
                raise InputError(path, f"{where}: is given on the command line, not by a recipe")
            elif key not in settings:
                raise InputError(path, f"unknown key {where!r} (not a setting of dance2video-train {command})")
            else:
                values[key] = _check_value(path, where, settings[key], v)
        checked.append(values)
    return Recipe(path.stem, path, command, checked, data, hashlib.sha256(raw).hexdigest())


def _resolve_path(value: str, key: str, base: Path, weights_name: str, shipped: Path) -> str:
    if key == "init" and value == "shipped":
        return str(shipped)
    if key == "init" and value.startswith("stage") and value[5:].isdigit():
        return str(base / value / weights_name)
    return str(base / value) if not Path(value).is_absolute() else value


def apply(
    args: argparse.Namespace, command: str, out_dest: str, weights_name: str, shipped: Path
) -> tuple[Recipe | None, int]:
    """Fill ``args`` with every setting: a flag given, else the recipe stage's value, else the
    default. Returns (the recipe or None, the stage number). A recipe of several stages moves
    ``args.<out_dest>`` to RUN_DIR/stageN."""
    settings: dict[str, Setting] = args.settings
    values, recipe, stage = {}, None, 1
    if args.recipe is None:
        if args.stage is not None:
            raise InputError(None, "--stage needs --recipe")
    else:
        recipe = load(args.recipe, command, settings)
        n = len(recipe.stages)
        if args.stage is None and n > 1:
            raise InputError(recipe.path, f"has {n} stages: run them in order with --stage 1 ... --stage {n}")
        stage = 1 if args.stage is None else args.stage
        if not 1 <= stage <= n:
            raise InputError(recipe.path, f"--stage {stage}: the recipe has {n} stage{'s' if n > 1 else ''}")
        base = Path(getattr(args, out_dest))
        if n > 1:
            setattr(args, out_dest, str(base / f"stage{stage}"))
        values = {k: v for k, v in recipe.stages[stage - 1].items() if k not in STAGE_NOTES}
        for key in PATH_SETTINGS:
            if isinstance(values.get(key), str):
                values[key] = _resolve_path(values[key], key, base, weights_name, shipped)
    for dest, s in settings.items():
        if getattr(args, dest, None) is None:
            setattr(args, dest, values.get(dest, s.default))
    return recipe, stage
