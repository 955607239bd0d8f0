"""Write the Sphinx inventories (``objects.inv``) of TorchRL, tensordict and torch, offline.

``docs/conf.py`` points ``intersphinx_mapping`` at ``docs/_inventories/{torchrl,tensordict,torch}.inv``,
so ``:class:`~torchrl.envs.Transform``` and autodoc's base classes (``torchrl.envs.transforms.transforms.Transform``)
link to the projects' own stable docs while the build needs no network. Run from the repository root with the
docs' virtualenv (the installed packages are the ones introspected)::

    .venv/bin/python docs/make_inventories.py

How each inventory is made:

* TorchRL and tensordict: ``docs/_inventories/<project>_pages.txt`` lists the objects that have a page in the
  project's reference (the ``autosummary``, ``autoclass`` and ``autofunction`` entries of its
  ``docs/source/reference/*.rst``; the file's first line names the commit). Each is imported from the installed
  package (names the installed version lacks are dropped), and every public name it is reachable under (each
  public module that exports it, and ``obj.__module__``, the name autodoc writes for a base class) points at
  that page. A class's public methods and attributes (those the project defines) point at their anchors on
  its page, under the documented name. Regenerate a list from a checkout with
  ``--pages-from torchrl=<rl checkout> --pages-from tensordict=<tensordict checkout>``.
* torch: its documentation's URL scheme applied to ``torch``'s public functions and classes, ``torch.Tensor``'s
  methods, ``torch.nn`` (modules, ``functional``, ``init``, ``utils``), ``torch.optim`` (and ``lr_scheduler``),
  ``torch.func``, ``torch.distributions`` and ``torch.utils.data``.

The files are small (zlib-compressed, as Sphinx writes them); ``tests/test_docs.py`` checks that they resolve
the names the docstrings use.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import re
import subprocess
import sys
import zlib
from collections.abc import Iterable, Iterator
from pathlib import Path

OUT = Path(__file__).resolve().parent / "_inventories"
URLS = {  # the base URL of each project's stable docs (what intersphinx_mapping names)
    "torchrl": "https://docs.pytorch.org/rl/stable/",
    "tensordict": "https://docs.pytorch.org/tensordict/stable/",
    "torch": "https://docs.pytorch.org/docs/stable/",
}
PAGE = {"torchrl": "reference/generated/{}.html", "tensordict": "reference/generated/{}.html"}

Entry = tuple[str, str, str]  # (name, "py:class" / "py:function" / ..., uri relative to the base URL)


# ------------------------------------------------------------------------------------ reading the installed API
def resolve(name: str):
    """The object called ``name`` (``pkg.mod.Class.attr``), importing the longest module prefix; None if absent."""
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except Exception:  # noqa: BLE001 - a missing optional dependency, or not a module
            continue
        try:
            for attr in parts[i:]:
                obj = getattr(obj, attr)
        except AttributeError:
            return None
        return obj
    return None


def role_of(obj) -> str | None:
    if inspect.isclass(obj):
        return "py:exception" if issubclass(obj, BaseException) else "py:class"
    if inspect.isfunction(obj) or inspect.isbuiltin(obj) or callable(obj):
        return "py:function"
    return None


def public_modules(package: str) -> list:
    """The imported modules of ``package`` whose dotted names have no ``_``-prefixed part."""
    return [m for n, m in sorted(sys.modules.items()) if m is not None and (n == package or n.startswith(package + "."))
            and not any(p.startswith("_") for p in n.split("."))]  # fmt: skip


def aliases(obj, modules: Iterable) -> set[str]:
    """Every ``package.name`` that exports ``obj`` (a package, or a module listing it in ``__all__``), and the
    name it is defined under (``obj.__module__``: what autodoc writes for a base class)."""
    out = set()
    for mod in modules:
        exported = getattr(mod, "__all__", None)
        if exported is None and not hasattr(mod, "__path__"):
            continue  # a plain module that merely imports the object
        for attr, value in list(vars(mod).items()):
            if value is obj and not attr.startswith("_") and (exported is None or attr in exported):
                out.add(f"{mod.__name__}.{attr}")
    qualname, module = getattr(obj, "__qualname__", None), getattr(obj, "__module__", None)
    if qualname and module and "<" not in qualname:
        out.add(f"{module}.{qualname}")
    return out


def members(cls, package: str | None = None) -> Iterator[tuple[str, str]]:
    """``(name, role)`` of a class's public methods, properties and attributes (its own and inherited).

    With ``package``, only those a class of that package defines (not ``nn.Module``'s, say, on a TorchRL class).
    """
    for attr in dir(cls):
        if attr.startswith("_"):
            continue
        owner = next((k for k in cls.__mro__ if attr in vars(k)), None)
        if package is not None and not getattr(owner, "__module__", "").startswith(package + "."):
            continue
        try:
            value = inspect.getattr_static(cls, attr)
        except AttributeError:
            continue
        if isinstance(value, property):
            yield attr, "py:property"
        elif isinstance(value, (staticmethod, classmethod)) or callable(value):
            yield attr, "py:method"
        else:
            yield attr, "py:attribute"


# ------------------------------------------------------------------------------------ TorchRL and tensordict
def read_pages(path: Path) -> list[str]:
    return [line.strip() for line in path.read_text().splitlines() if line.strip() and not line.startswith("#")]


def pages_from_checkout(checkout: Path, package: str) -> list[str]:
    """The documented names in ``<checkout>/docs/source/reference/*.rst`` (autosummary, autoclass, autofunction)."""
    names = set()
    for rst in sorted((checkout / "docs" / "source" / "reference").rglob("*.rst")):
        current, in_summary = None, False
        for line in rst.read_text().splitlines():
            if m := re.match(r"\s*\.\. (?:currentmodule|module|automodule):: (\S+)", line):
                current, in_summary = m.group(1), False
            elif re.match(r"\s*\.\. autosummary::", line):
                in_summary = True
            elif m := re.match(r"\s*\.\. auto(?:class|function):: ([\w.]+)", line):
                names.add(m.group(1) if m.group(1).startswith(package + ".") else f"{current}.{m.group(1)}")
            elif in_summary and line.strip() and not line.strip().startswith(":"):
                if not line[:1].isspace():
                    in_summary = False
                elif current and re.fullmatch(r"[\w.]+", entry := line.strip()):
                    names.add(entry if entry.startswith(package + ".") else f"{current}.{entry}")
    return sorted(n for n in names if n.startswith(package + "."))


def documented_entries(project: str, pages: list[str]) -> list[Entry]:
    found = [(name, resolve(name)) for name in pages]
    found = [(name, obj) for name, obj in found if obj is not None and role_of(obj) is not None]
    modules = public_modules(project)
    entries: list[Entry] = []
    for name, obj in found:
        uri = PAGE[project].format(name) + "#" + name
        role = role_of(obj)
        for alias in sorted(aliases(obj, modules) | {name}):
            entries.append((alias, role, uri))
        if inspect.isclass(obj):  # members under the documented name only (:meth:`~torchrl.envs.EnvBase.rollout`)
            for attr, member_role in members(obj, project):
                entries.append((f"{name}.{attr}", member_role, f"{PAGE[project].format(name)}#{name}.{attr}"))
    return entries


# ------------------------------------------------------------------------------------ torch
TORCH_SPECIAL = {  # torch's names documented on a topic page rather than a generated one
    "torch.Tensor": "tensors.html#torch.Tensor",
    "torch.Size": "size.html#torch.Size",
    "torch.device": "tensor_attributes.html#torch.device",
    "torch.dtype": "tensor_attributes.html#torch.dtype",
    "torch.layout": "tensor_attributes.html#torch.layout",
    "torch.memory_format": "tensor_attributes.html#torch.memory_format",
}
TORCH_MODULES = {
    "torch": "torch.html#module-torch",
    "torch.nn": "nn.html#module-torch.nn",
    "torch.nn.functional": "nn.functional.html#module-torch.nn.functional",
    "torch.nn.init": "nn.init.html#module-torch.nn.init",
    "torch.optim": "optim.html#module-torch.optim",
    "torch.func": "func.html#module-torch.func",
    "torch.distributions": "distributions.html#module-torch.distributions",
    "torch.utils.data": "data.html#module-torch.utils.data",
}


def generated(name: str) -> str:
    return f"generated/{name}.html#{name}"


def torch_entries() -> list[Entry]:
    import torch
    import torch.distributions
    import torch.func
    import torch.nn.functional
    import torch.nn.init
    import torch.nn.utils
    import torch.optim.lr_scheduler
    import torch.utils.data

    entries: list[Entry] = [(name, "py:module", uri) for name, uri in TORCH_MODULES.items()]

    def add(obj, name: str, uri: str) -> None:
        role = role_of(obj)
        if role is None:
            return
        names = {name}
        qualname, module = getattr(obj, "__qualname__", None), getattr(obj, "__module__", None)
        if inspect.isclass(obj) and qualname and module and "<" not in qualname:
            names.add(f"{module}.{qualname}")  # torch.nn.modules.module.Module, autodoc's base-class name
        entries.extend((n, role, uri) for n in sorted(names))

    def public(module, names: Iterable[str] | None = None) -> Iterator[tuple[str, object]]:
        names = getattr(module, "__all__", None) if names is None else names
        if names is None:
            names = [n for n, v in vars(module).items() if getattr(v, "__module__", "").startswith(module.__name__)]
        for attr in sorted(set(names)):
            if not attr.startswith("_") and (obj := getattr(module, attr, None)) is not None:
                yield attr, obj

    for attr, obj in public(torch):
        name = f"torch.{attr}"
        if inspect.ismodule(obj):
            continue
        add(obj, name, TORCH_SPECIAL.get(name, generated(name)))
    for attr, role in members(torch.Tensor):
        entries.append((f"torch.Tensor.{attr}", role, generated(f"torch.Tensor.{attr}")))
    for attr, obj in public(torch.nn):
        if inspect.isclass(obj) and issubclass(obj, torch.nn.Module):
            add(obj, f"torch.nn.{attr}", generated(f"torch.nn.{attr}"))
    parameter = "generated/torch.nn.parameter.Parameter.html#torch.nn.parameter.Parameter"
    entries += [("torch.nn.Parameter", "py:class", parameter), ("torch.nn.parameter.Parameter", "py:class", parameter)]
    for attr, role in members(torch.nn.Module):
        for cls in ("torch.nn.Module", "torch.nn.modules.module.Module"):
            entries.append((f"{cls}.{attr}", role, f"generated/torch.nn.Module.html#torch.nn.Module.{attr}"))
    for attr, obj in public(torch.nn.functional):
        if inspect.isfunction(obj) or inspect.isbuiltin(obj):
            add(obj, f"torch.nn.functional.{attr}", generated(f"torch.nn.functional.{attr}"))
    for attr, obj in public(torch.nn.init, [n for n in dir(torch.nn.init) if n.endswith("_")]):
        add(obj, f"torch.nn.init.{attr}", f"nn.init.html#torch.nn.init.{attr}")
    for attr, obj in public(torch.nn.utils, ["clip_grad_norm_", "clip_grad_value_", "parameters_to_vector",
                                              "vector_to_parameters"]):  # fmt: skip
        add(obj, f"torch.nn.utils.{attr}", generated(f"torch.nn.utils.{attr}"))
    for attr, obj in public(torch.optim):
        if inspect.isclass(obj) and issubclass(obj, torch.optim.Optimizer):
            optimizer = obj is torch.optim.Optimizer
            uri = "optim.html#torch.optim.Optimizer" if optimizer else generated(f"torch.optim.{attr}")
            add(obj, f"torch.optim.{attr}", uri)
    for attr, obj in public(torch.optim.lr_scheduler):
        if inspect.isclass(obj) and issubclass(obj, torch.optim.lr_scheduler.LRScheduler):
            add(obj, f"torch.optim.lr_scheduler.{attr}", generated(f"torch.optim.lr_scheduler.{attr}"))
    for attr, obj in public(torch.func):
        add(obj, f"torch.func.{attr}", generated(f"torch.func.{attr}"))
    for attr, obj in public(torch.distributions):
        if inspect.isclass(obj):  # documented under the defining module: torch.distributions.normal.Normal
            target = f"{obj.__module__}.{obj.__qualname__}"
            add(obj, f"torch.distributions.{attr}", f"distributions.html#{target}")
    for attr, obj in public(torch.utils.data, ["DataLoader", "Dataset", "IterableDataset", "TensorDataset",
                                                "Sampler", "random_split", "default_collate"]):  # fmt: skip
        add(obj, f"torch.utils.data.{attr}", f"data.html#torch.utils.data.{attr}")
    return entries


# ------------------------------------------------------------------------------------ writing
def write_inventory(path: Path, project: str, version: str, entries: list[Entry]) -> int:
    """Sphinx's inventory format, version 2: a plain header, then zlib-compressed lines (written here: Sphinx's own
    writer, ``sphinx.util.inventory.InventoryFile.dump``, needs a build environment and its domains)."""
    seen, lines = set(), []
    for name, role, uri in sorted(entries):
        if (name, role) in seen or " " in name:
            continue
        seen.add((name, role))
        uri = uri[: -len(name)] + "$" if uri.endswith("#" + name) else uri  # Sphinx's shorthand for the name
        lines.append(f"{name} {role} 1 {uri} -\n")
    header = (f"# Sphinx inventory version 2\n# Project: {project}\n# Version: {version}\n"
              "# The remainder of this file is compressed using zlib.\n")  # fmt: skip
    path.write_bytes(header.encode() + zlib.compress("".join(lines).encode(), 9))
    return len(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pages-from", action="append", default=[], metavar="PROJECT=CHECKOUT",
                        help="rewrite docs/_inventories/<project>_pages.txt from the project's checkout")  # fmt: skip
    args = parser.parse_args(argv)
    OUT.mkdir(exist_ok=True)
    for spec in args.pages_from:
        project, checkout = spec.split("=", 1)
        commit = subprocess.run(["git", "-C", checkout, "rev-parse", "HEAD"], capture_output=True, text=True).stdout
        names = pages_from_checkout(Path(checkout), project)
        (OUT / f"{project}_pages.txt").write_text(
            f"# the documented names of {project}'s docs/source/reference at {commit.strip() or 'unknown'}\n"
            + "\n".join(names) + "\n"
        )
    for project in ("torchrl", "tensordict", "torch"):
        version = importlib.import_module(project).__version__
        if project == "torch":
            entries = torch_entries()
        else:
            entries = documented_entries(project, read_pages(OUT / f"{project}_pages.txt"))
        n = write_inventory(OUT / f"{project}.inv", project, str(version), entries)
        size = (OUT / f"{project}.inv").stat().st_size
        print(f"{OUT / f'{project}.inv'}: {n} entries, {size // 1024} KiB ({project} {version})")


if __name__ == "__main__":
    main()
