"""The library's import layering: no circle among the env modules, and scale-out does not import training."""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parent.parent / "postbc"


def module_name(path: Path) -> str:
    parts = path.relative_to(PKG.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def is_module(name: str) -> bool:
    return (PKG.parent / Path(*name.split("."))).with_suffix(".py").exists() or (
        PKG.parent / Path(*name.split(".")) / "__init__.py"
    ).exists()


def imports_of(path: Path) -> set[str]:
    """The postbc modules a file imports, at any level (function bodies included)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("postbc")}
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("postbc") and not node.level:
            for a in node.names:  # `from postbc.envs import fork` imports the module postbc.envs.fork
                sub = f"{node.module}.{a.name}"
                found.add(sub if is_module(sub) else node.module)
    return found


def graph() -> dict[str, set[str]]:
    return {module_name(p): imports_of(p) for p in PKG.rglob("*.py")}


def cycles_within(prefix: str, edges: dict[str, set[str]]) -> list[list[str]]:
    """Import circles among the modules under ``prefix`` (a package's ``__init__`` importing its own modules is the
    package's, not a circle; a module importing its package's ``__init__`` is counted)."""
    nodes = {m for m in edges if m.startswith(prefix)}
    sub = {m: {d for d in edges[m] if d in nodes and not (m == prefix and d.startswith(prefix + "."))} for m in nodes}
    found, state = [], {}

    def visit(m, path):
        state[m] = "open"
        for d in sorted(sub[m]):
            if state.get(d) == "open":
                found.append(path[path.index(d):] + [d])
            elif d not in state:
                visit(d, path + [d])
        state[m] = "done"

    for m in sorted(nodes):
        if m not in state:
            visit(m, [m])
    return found


def test_the_env_modules_import_no_circle():
    assert cycles_within("postbc.envs", graph()) == []


def test_scale_out_does_not_import_training():
    """postbc.train uses postbc.distributed (collectors, DDP); the reverse arrow would make a circle."""
    edges = graph()
    back = {m: sorted(d for d in deps if d.startswith("postbc.train")) for m, deps in edges.items()
            if m.startswith("postbc.distributed")}  # fmt: skip
    assert {m: d for m, d in back.items() if d} == {}


def test_nothing_outside_recipes_imports_a_recipe():
    """Recipes are thin entry points over postbc.pipeline: the library, benchmarks, studies, tools and tests import
    the library (the tests of a recipe's own command line excepted)."""
    root = PKG.parent
    recipe_cli_tests = {"tests/test_demo.py", "tests/test_toy_fork_recipe.py", "tests/test_recipes.py"}
    found = []
    for folder in ("postbc", "benchmarks", "studies", "tools", "tests", "docs"):
        for path in sorted((root / folder).rglob("*.py")):
            if str(path.relative_to(root)) in recipe_cli_tests:
                continue
            for node in ast.walk(ast.parse(path.read_text())):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
                if isinstance(node, ast.ImportFrom) and node.module and not node.level:
                    names = [node.module]
                found += [f"{path.relative_to(root)}: {n}" for n in names if n == "recipes" or n.startswith("recipes.")]
    assert found == []


def test_the_recipe_pipeline_is_the_top_layer():
    """postbc.pipeline (the recipe's stages) builds on the rest of the library; nothing below it imports it."""
    edges = graph()
    up = {m: sorted(d for d in deps if d.startswith("postbc.pipeline")) for m, deps in edges.items()
          if not m.startswith("postbc.pipeline")}  # fmt: skip
    assert {m: d for m, d in up.items() if d} == {}
