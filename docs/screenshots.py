"""Open the built site in headless Chromium and save screenshots of the quickstart and a tutorial page.

``make docs-check`` (not part of ``make test``): builds the site, then writes ``docs/screenshots/*.png``
(committed, so a reader sees what the site looks like without building it).
Chromium is Debian's package (``apt-get install chromium``); the script says so when it is missing.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

from PIL import Image  # matplotlib's dependency

ROOT = Path(__file__).resolve().parent.parent
SITE = ROOT / "site"
PAGES = {"quickstart": "index.html", "tutorial_finetuning": "tutorials/finetuning.html", "api_transforms":
         "api/transforms.html"}  # fmt: skip


def main() -> None:
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        sys.exit("docs-check needs Chromium: apt-get install chromium")
    out = ROOT / "docs" / "screenshots"
    out.mkdir(parents=True, exist_ok=True)
    for name, page in PAGES.items():
        if not (SITE / page).exists():
            sys.exit(f"{SITE / page} is missing: run `make docs` first")
        shot = out / f"{name}.png"
        subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--window-size=1280,1600",
                        f"--screenshot={shot}", (SITE / page).as_uri()],
                       check=True, capture_output=True, timeout=120)  # fmt: skip
        small = Image.open(shot).convert("RGB").quantize(colors=64, method=Image.Quantize.MEDIANCUT)
        small.save(shot, optimize=True)  # 64 colours: ~90 KiB instead of ~290, text stays sharp
        print(f"{shot} ({shot.stat().st_size // 1024} KiB)")


if __name__ == "__main__":
    main()
