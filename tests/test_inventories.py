"""The docs link to TorchRL, tensordict and torch offline: the committed inventories resolve the names we use.

``docs/_inventories/*.inv`` are written by ``docs/make_inventories.py`` from the installed packages; Sphinx's
intersphinx reads them instead of downloading ``objects.inv``. These tests read them with Sphinx's own loader,
check that every TorchRL / tensordict / torch name a docstring cross-references (and the base classes autodoc
writes) resolves, and build a two-line page with the site's intersphinx settings to see the links appear.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
import tensordict
import torch
import torchrl
from sphinx.util.inventory import InventoryFile

ROOT = Path(__file__).resolve().parent.parent
INVENTORIES = ROOT / "docs" / "_inventories"
BASES = {"torchrl": "https://docs.pytorch.org/rl/stable/", "tensordict": "https://docs.pytorch.org/tensordict/stable/",
         "torch": "https://docs.pytorch.org/docs/stable/"}  # fmt: skip


def load(project: str):
    with (INVENTORIES / f"{project}.inv").open("rb") as f:
        return InventoryFile.load(f, BASES[project], lambda base, uri: base + uri)


def lookup(inventory, name: str) -> str | None:
    for objects in inventory.values():
        if name in objects:
            item = objects[name]
            return item.uri if hasattr(item, "uri") else item[2]
    return None


@pytest.mark.parametrize(
    ("project", "name", "page"),
    [
        ("torchrl", "torchrl.envs.Transform", "reference/generated/torchrl.envs.transforms.Transform.html"),
        ("torchrl", "torchrl.envs.transforms.Transform", "reference/generated/torchrl.envs.transforms.Transform.html"),
        ("torchrl", "torchrl.objectives.ClipPPOLoss", "reference/generated/torchrl.objectives.ClipPPOLoss.html"),
        ("torchrl", "torchrl.objectives.SACLoss", "reference/generated/torchrl.objectives.SACLoss.html"),
        ("torchrl", "torchrl.envs.EnvBase.rollout", "reference/generated/torchrl.envs.EnvBase.html"),
        ("tensordict", "tensordict.TensorDict", "reference/generated/tensordict.TensorDict.html"),
        ("tensordict", "tensordict.nn.TensorDictModule", "reference/generated/tensordict.nn.TensorDictModule.html"),
        ("torch", "torch.nn.Module", "generated/torch.nn.Module.html"),
        ("torch", "torch.Tensor", "tensors.html"),
        ("torch", "torch.optim.AdamW", "generated/torch.optim.AdamW.html"),
        ("torch", "torch.distributions.Normal", "distributions.html"),
    ],
)
def test_inventory_resolves(project, name, page):
    uri = lookup(load(project), name)
    assert uri is not None, f"{name} is not in docs/_inventories/{project}.inv"
    assert uri.startswith(BASES[project] + page), uri


def test_base_classes_resolve_under_their_defining_module():
    """autodoc's "Bases:" line names ``obj.__module__``'s path (``torchrl.envs.transforms._base.Transform``)."""
    from tensordict.nn import TensorDictModuleBase
    from torchrl.envs import Transform
    from torchrl.objectives import LossModule

    for project, cls in (("torchrl", Transform), ("torchrl", LossModule), ("tensordict", TensorDictModuleBase),
                         ("torch", torch.nn.Module)):  # fmt: skip
        name = f"{cls.__module__}.{cls.__qualname__}"
        assert lookup(load(project), name) is not None, name


def test_every_cross_referenced_name_resolves():
    """Each ``:class:`~torchrl...``` (or tensordict / torch) role in the library and the docs points somewhere."""
    role = re.compile(r":(?:class|func|meth|attr|mod|obj|exc|data):`~?((?:torchrl|tensordict|torch)\.[\w.]+)`")
    sources = [*(ROOT / "postbc").rglob("*.py"), *(ROOT / "docs").rglob("*.md"), *(ROOT / "docs").rglob("*.rst")]
    names = {m.group(1) for path in sources for m in role.finditer(path.read_text())}
    assert names, "no cross-reference found: the pattern is wrong"
    inventories = {project: load(project) for project in BASES}
    missing = sorted(n for n in names if lookup(inventories[n.split(".")[0]], n) is None)
    assert not missing, f"not in docs/_inventories (rerun docs/make_inventories.py, or fix the name): {missing}"


def test_inventories_are_of_the_installed_versions():
    for project, module in (("torchrl", torchrl), ("tensordict", tensordict), ("torch", torch)):
        header = (INVENTORIES / f"{project}.inv").read_bytes().split(b"\n", 3)[2].decode()
        assert header == f"# Version: {module.__version__}", (project, header)


def test_a_built_page_links_to_the_three_projects(tmp_path: Path):
    site = ROOT / "docs" / "conf.py"  # the site's own intersphinx settings, nothing else
    (tmp_path / "conf.py").write_text(
        f"import runpy\nsite = runpy.run_path({str(site)!r})\nextensions = ['sphinx.ext.intersphinx']\n"
        "intersphinx_mapping = site['intersphinx_mapping']\nintersphinx_timeout = site['intersphinx_timeout']\n"
    )
    (tmp_path / "index.rst").write_text(
        "Links\n=====\n\n:class:`~torchrl.envs.Transform`, :class:`tensordict.TensorDict`, :class:`torch.nn.Module`.\n"
    )
    build = [sys.executable, "-m", "sphinx", "-W", "-q", "-b", "html", str(tmp_path), str(tmp_path / "out")]
    done = subprocess.run(build, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    html = (tmp_path / "out" / "index.html").read_text()
    for url in ("https://docs.pytorch.org/rl/stable/reference/generated/torchrl.envs.transforms.Transform.html",
                "https://docs.pytorch.org/tensordict/stable/reference/generated/tensordict.TensorDict.html",
                "https://docs.pytorch.org/docs/stable/generated/torch.nn.Module.html"):  # fmt: skip
        assert f'href="{url}#' in html, url
