"""The layout's rules, checked from static imports (ast, nothing is imported): who may import
whom, no cycles, no import by string, no sys.path edits outside scripts. Each rule is also
shown to catch a planted violation in a throwaway tree."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("generator", "renderer", "train")

# (importer, imported, importers excepted, imported excepted, why): prefixes of dotted names
FORBIDDEN = [
    ("generator", "renderer", (), (), "generator knows nothing of images"),
    ("generator", "train", (), (), "nothing imports train"),
    ("renderer", "train", (), (), "nothing imports train"),
    ("generator.contract", "generator", (), ("generator.contract",), "the shared contract stands on nothing of ours"),
    (
        "renderer",
        "renderer.app",
        ("renderer.app", "=renderer"),
        (),
        "the app sits on top of rendering and detection (the package's __init__ offers the API's Pipeline)",
    ),
    (
        "renderer.detect",
        "renderer",
        (),
        ("renderer.detect", "renderer.video"),
        "pose detection needs only the contract and video I/O",
    ),
    ("train", "train.commands", ("train.commands", "=train.cli"), (), "only the CLI loads the commands"),
    # train's roles, bottom up: run and data stand alone, evaluation measures the data, the
    # corpus is danced by a teacher and measured, each training stands on run and data.
    ("train.run", "train", (), ("train.run",), "a training run knows no model and no data set"),
    ("train.data", "train", (), ("train.data",), "the data sets stand on nothing else of train"),
    ("train.evaluation", "train", (), ("train.evaluation", "train.data"), "measuring needs only the data"),
    (
        "train.corpus",
        "train",
        (),
        ("train.corpus", "train.data", "train.evaluation"),
        "the corpus is built from the data and measured, never trained",
    ),
    (
        "train.generator_training",
        "train",
        (),
        ("train.generator_training", "train.data", "train.run"),
        "the generator's training needs only data and the run (no evaluation, no renderer training)",
    ),
    (
        "train.renderer_training",
        "train",
        (),
        ("train.renderer_training", "train.run"),
        "the renderer's training needs only the run (its dancer folder reader is its own)",
    ),
    (
        "renderer",
        "renderer.app.commands",
        ("renderer.app.commands", "=renderer.app.cli"),
        (),
        "only the CLI loads the commands",
    ),
]


def module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(root: Path, path: Path) -> list[tuple[str, int]]:
    """(module, line) of every import in the file, at any depth (lazy imports count too)."""
    tree = ast.parse(path.read_text(), str(path))
    me = module_name(root, path).split(".")
    package = me if path.name == "__init__.py" else me[:-1]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[: len(package) - node.level + 1] + ([base] if base else []))
            # "from pkg import module" imports pkg.module; "from pkg import name" imports pkg
            # (but a module's own ancestor packages are loaded before it anyway: no edge).
            for a in node.names:
                sub = root / Path(*f"{base}.{a.name}".split("."))
                if sub.with_suffix(".py").exists() or sub.is_dir():
                    found.append((f"{base}.{a.name}", node.lineno))
                elif not _under(".".join(me), base) or base == ".".join(me):
                    found.append((base, node.lineno))
    return found


def package_files(root: Path) -> list[Path]:
    return sorted(p for pkg in PACKAGES if (root / pkg).is_dir() for p in (root / pkg).rglob("*.py"))


def _under(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def layering_violations(root: Path) -> list[str]:
    out = []
    for path in package_files(root):
        me = module_name(root, path)
        for target, line in imports_of(root, path):
            for importer, imported, ok_importers, ok_imported, why in FORBIDDEN:
                if not (_under(me, importer) and _under(target, imported)):
                    continue
                if any(me == p[1:] if p.startswith("=") else _under(me, p) for p in ok_importers):
                    continue
                if any(_under(target, p) for p in ok_imported):
                    continue
                out.append(f"{path.relative_to(root)}:{line}: {me} imports {target} ({why})")
    return out


def import_cycles(root: Path) -> list[list[str]]:
    """Cycles in the graph of our modules (an import of a package counts as its __init__)."""
    files = {module_name(root, p): p for p in package_files(root)}
    graph = {m: sorted({t for t, _ in imports_of(root, p) if t in files and t != m}) for m, p in files.items()}
    cycles, state, stack = [], {}, []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for t in graph[m]:
            if state.get(t) == "open":
                cycles.append(stack[stack.index(t) :] + [t])
            elif t not in state:
                visit(t)
        stack.pop()
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m)
    return cycles


def _is_script(tree: ast.Module) -> bool:
    return any(isinstance(n, ast.If) and "__main__" in ast.unparse(n.test) for n in tree.body)


def string_import_and_path_violations(root: Path) -> list[str]:
    """importlib.import_module / __import__ anywhere in the packages; find_spec of one of our own
    modules; sys.path edits outside scripts (benchmarks, examples and test helpers run as scripts)."""
    out = []
    files = package_files(root) + sorted(
        p for d in ("tests", "benchmarks", "examples") if (root / d).is_dir() for p in (root / d).rglob("*.py")
    )
    for path in files:
        tree = ast.parse(path.read_text(), str(path))
        in_package = path.relative_to(root).parts[0] in PACKAGES
        script = _is_script(tree)
        for node in ast.walk(tree):
            if isinstance(node, ast.Call):
                fn = ast.unparse(node.func)
                if in_package and (fn.endswith("import_module") or fn == "__import__"):
                    out.append(f"{path.relative_to(root)}:{node.lineno}: import by string ({fn})")
                if (
                    in_package
                    and fn.endswith("find_spec")
                    and node.args
                    and isinstance(node.args[0], ast.Constant)
                    and str(node.args[0].value).split(".")[0] in PACKAGES
                ):
                    out.append(f"{path.relative_to(root)}:{node.lineno}: looks up our own module by string")
                if fn.startswith("sys.path.") and not script:
                    out.append(f"{path.relative_to(root)}:{node.lineno}: sys.path edit outside a script")
            if isinstance(node, (ast.Assign, ast.AugAssign)) and not script:
                targets = node.targets if isinstance(node, ast.Assign) else [node.target]
                if any(ast.unparse(t).startswith("sys.path") for t in targets):
                    out.append(f"{path.relative_to(root)}:{node.lineno}: sys.path edit outside a script")
    return out


# --- the repository --------------------------------------------------------------------------


def test_layers_import_only_downwards():
    assert layering_violations(ROOT) == []


def test_no_import_cycles():
    assert import_cycles(ROOT) == []


def test_no_import_by_string_and_no_sys_path_edits():
    assert string_import_and_path_violations(ROOT) == []


def test_one_name_per_thing():
    """One class per config name across the packages, and one spelling of normalize."""
    classes: dict[str, list[str]] = {}
    for path in package_files(ROOT):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ClassDef):
                classes.setdefault(node.name, []).append(module_name(ROOT, path))
            if (
                isinstance(node, (ast.FunctionDef, ast.ClassDef, ast.Name))
                and "normalis" in getattr(node, "name", getattr(node, "id", "")).lower()
            ):
                pytest.fail(f"{path}: British spelling of normalize in a name")
    twice = {name: where for name, where in classes.items() if len(where) > 1}
    assert twice == {}


# --- the checks catch planted faults ---------------------------------------------------------


def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        p = tmp_path / name
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    for pkg in PACKAGES:
        (tmp_path / pkg).mkdir(exist_ok=True)
        (tmp_path / pkg / "__init__.py").touch()
    return tmp_path


def test_planted_upward_and_lazy_imports_are_caught(tmp_path):
    root = _tree(
        tmp_path,
        {
            "generator/contract/__init__.py": "",
            "generator/contract/poses.py": "from generator import music\n",  # contract -> model
            "generator/music.py": "def f():\n    from renderer.render import R\n",  # lazy, upward
            "renderer/render.py": "from train import trainer\n",  # renderer -> train
            "renderer/detect/__init__.py": "",
            "renderer/detect/backends.py": "from renderer.video import read\nfrom renderer.app import cli\n",
            "renderer/video.py": "",
            "renderer/app/__init__.py": "",
            "renderer/app/cli.py": "",
            "train/trainer.py": "from .commands import run\n",
            "train/commands/__init__.py": "",
            "train/commands/run.py": "",
        },
    )
    found = "\n".join(layering_violations(root))
    assert "generator.contract.poses imports generator.music" in found
    assert "generator.music imports renderer.render" in found
    assert "renderer.render imports train" in found
    assert "renderer.detect.backends imports renderer.app" in found
    assert "renderer.detect.backends imports renderer.video" not in found
    assert "train.trainer imports train.commands" in found


def test_planted_imports_across_train_roles_are_caught(tmp_path):
    files = {
        f"train/{p}/__init__.py": ""
        for p in ("run", "data", "evaluation", "corpus", "generator_training", "renderer_training")
    }
    root = _tree(
        tmp_path,
        {
            **files,
            "train/run/loop.py": "from train.data import datasets\n",  # run -> data
            "train/data/datasets.py": "def f():\n    from train.evaluation import metrics\n",  # data -> evaluation
            "train/evaluation/metrics.py": "",
            "train/evaluation/judge.py": "from train.data import datasets\n",
            "train/evaluation/report.py": "from train.corpus import graph\n",  # evaluation -> corpus
            "train/corpus/graph.py": "from train.evaluation import metrics\nfrom train.data import datasets\n",
            "train/generator_training/trainer.py": "from train.run import loop\nfrom train.evaluation import metrics\n",
            "train/renderer_training/trainer.py": "from train.generator_training import trainer\n",
        },
    )
    found = "\n".join(layering_violations(root))
    assert "train.run.loop imports train.data.datasets" in found
    assert "train.data.datasets imports train.evaluation.metrics" in found
    assert "train.evaluation.report imports train.corpus.graph" in found
    assert "train.generator_training.trainer imports train.evaluation.metrics" in found
    assert "train.renderer_training.trainer imports train.generator_training.trainer" in found
    for allowed in (
        "train.evaluation.judge imports",
        "train.corpus.graph imports",
        "train.generator_training.trainer imports train.run",
    ):
        assert allowed not in found


def test_planted_cycle_and_string_import_are_caught(tmp_path):
    root = _tree(
        tmp_path,
        {
            "train/a.py": "import train.b\n",
            "train/b.py": "def f():\n    from train import a\n",
            "train/c.py": "import importlib\nm = importlib.import_module('train.a')\n",
            "tests/test_x.py": "import sys\nsys.path.insert(0, 'x')\n",
            "benchmarks/bench.py": "import sys\nsys.path.insert(0, 'x')\nif __name__ == '__main__':\n    pass\n",
        },
    )
    assert ["train.a", "train.b", "train.a"] in import_cycles(root)
    found = "\n".join(string_import_and_path_violations(root))
    assert "train/c.py:2: import by string" in found
    assert "tests/test_x.py:2: sys.path edit" in found
    assert "bench.py" not in found
