"""The README's Python snippet runs as written (it cannot rot)."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_readme_snippet_runs():
    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)
    assert len(blocks) == 1, f"expected one Python snippet in README.md, found {len(blocks)}"
    namespace: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), namespace)  # noqa: S102 - the project's own README
    assert 0.0 <= namespace["result"]["success_rate"] <= 1.0
    assert namespace["result"]["num_episodes"] == 5
    assert namespace["annotated"].shape == namespace["demos"].shape  # one posterior factor per demo row
