"""Screenshot of the QC report of the sample_data run: docs/report_screenshot.png.

    python pipelines/report_screenshot.py [--run out/sample] [--out docs/report_screenshot.png]

Runs sample_data/ into RUN (serial) unless RUN holds a run output already, writes its
report with the preset table (``photoforce.report.write_report``), opens it in headless
Chromium (``tests/browser.py``: system chromium, chromedriver, selenium) and keeps the
top ``TOP_PX`` CSS px of the full-page screenshot, scaled to ``WIDTH_PX`` wide, as a
256-colour PNG.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from PIL import Image

from photoforce.config import load_scene
from photoforce.pipeline import run_folder
from photoforce.report import write_report

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from browser import inspect_page  # noqa: E402  (the tests' helper, not a package)

TOP_PX = 2500
WIDTH_PX = 1000


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", default="out/sample", help="run output folder (made if absent)")
    ap.add_argument("--out", default=str(ROOT / "docs" / "report_screenshot.png"))
    args = ap.parse_args(argv)
    run = Path(args.run)
    if not (run / "summary.csv").is_file():
        sample = ROOT / "sample_data"
        run_folder(sample, run, load_scene(sample / "scene.toml"))
    report = write_report(run)
    with tempfile.TemporaryDirectory() as tmp:
        page = inspect_page(report, Path(tmp) / "full.png")
        if page.broken_images or page.console_errors:
            raise SystemExit(f"{report}: broken images {page.broken_images}, "
                             f"console errors {page.console_errors}")
        full = Image.open(page.screenshot)
        top = full.crop((0, 0, full.width, min(full.height, TOP_PX)))
    height = round(top.height * WIDTH_PX / top.width)
    shot = top.convert("RGB").resize((WIDTH_PX, height), Image.Resampling.LANCZOS)
    shot = shot.quantize(colors=256, method=Image.Quantize.FASTOCTREE)
    out = Path(args.out)
    shot.save(out, format="png", optimize=True)
    print(f"{len(page.images)} images, {report.stat().st_size} bytes of report; wrote {out} "
          f"({out.stat().st_size} bytes, {shot.width}x{shot.height})")


if __name__ == "__main__":
    main()
