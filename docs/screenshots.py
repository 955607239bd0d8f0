"""Open the built site in headless Chromium and save screenshots: the quickstart, a tutorial, two API pages.

``make docs-check`` (not part of ``make test``): builds the site, then writes ``docs/screenshots/*.png``
(committed, so a reader sees what the site looks like without building it).
Chromium is Debian's package (``apt-get install chromium``); the script says so when it is missing.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from PIL import Image  # matplotlib's dependency

ROOT = Path(__file__).resolve().parent.parent
SITE = ROOT / "site"
PAGES = {  # a "#anchor" shows the page scrolled there
    "quickstart": "index.html",
    "tutorial_finetuning": "tutorials/finetuning.html",
    "api_transforms": "api/transforms.html",
    "api_dsrl_math": "api/losses.html#module-postbc.losses.dsrl",  # formulas typeset by the site's own MathJax
}
WIDTH, HEIGHT = 1280, 1600
# The page is shown in a full-window iframe (headless Chromium's --screenshot draws a blank image for a URL with a
# fragment), scrolled to the anchor once MathJax has typeset the page (the formulas change its layout; the
# theme scrolls smoothly, which a headless window never finishes, so the scroll is instant);
# --timeout gives it the time before the picture is taken.
FRAME = """<!doctype html><html><body style="margin:0;overflow:hidden">
<iframe id="page" src="{src}" style="border:0;width:100%;height:{height}px"></iframe>
<script>
document.getElementById("page").addEventListener("load", async (event) => {{
  const win = event.target.contentWindow;
  if (win.MathJax && win.MathJax.startup) await win.MathJax.startup.promise;
  const target = {anchor} && win.document.getElementById({anchor});
  if (target) win.scrollTo({{top: target.getBoundingClientRect().top + win.scrollY, behavior: "instant"}});
}});
</script></body></html>"""


def main() -> None:
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        sys.exit("docs-check needs Chromium: apt-get install chromium")
    out = ROOT / "docs" / "screenshots"
    out.mkdir(parents=True, exist_ok=True)
    for name, page in PAGES.items():
        path, _, anchor = page.partition("#")
        if not (SITE / path).exists():
            sys.exit(f"{SITE / path} is missing: run `make docs` first")
        shot = out / f"{name}.png"
        with tempfile.TemporaryDirectory() as tmp:
            frame = Path(tmp) / "frame.html"
            frame.write_text(FRAME.format(src=(SITE / path).as_uri(), height=HEIGHT, anchor=json.dumps(anchor)))
            subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", f"--window-size={WIDTH},{HEIGHT}",
                            "--hide-scrollbars", "--allow-file-access-from-files", "--timeout=8000",
                            f"--screenshot={shot}", frame.as_uri()],
                           check=True, capture_output=True, timeout=120)  # fmt: skip
        small = Image.open(shot).convert("RGB").quantize(colors=64, method=Image.Quantize.MEDIANCUT)
        small.save(shot, optimize=True)  # 64 colours: ~90 KiB instead of ~290, text stays sharp
        print(f"{shot} ({shot.stat().st_size // 1024} KiB)")


if __name__ == "__main__":
    main()
