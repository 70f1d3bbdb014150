"""Widget speed in a real JupyterLab + Chromium: first render and brush-to-Python latency at 1k/10k/50k samples.

Run from the repository root (needs /usr/bin/chromium, playwright and the built JS)::

    PYTHONPATH=. python3 benchmarks/widgets.py [--sizes 1000 10000 50000] [--repeats 3] [--out FILE]

Measured, per sample count (recorded, never asserted):

- ``first_render_ms``: from Lab's run-cell command to the explorer's root being drawn (page clock); the cell
  builds ``SampleExplorer(df)`` from a DataFrame already in the kernel, so it includes packing the columns,
  the comm round trip, decoding and drawing every view.
- ``js_build_ms``: the part of that spent in the widget's render() (decoding + drawing, page clock).
- ``brush_to_python_ms``: from the mouse button going up at the end of a brush to the kernel's
  ``selected_ids`` observer firing (wall clock shared by this process and the kernel), median of repeats.
- ``redraw_all_views_ms``: redrawing every view (3 scatter plots, the histograms) after a brush (page clock).
- ``python_to_page_ms``: from ``ex.select(...)`` being sent to the kernel until the page shows the new count.

LabelTool (1k and 10k images, no image files): first render, click on a tile to the kernel's observer, and
typing a tag + clicking "add tag" until the page shows "saved" (the label file written and re-read).

If ``benchmarks/widgets_ii.py`` exists, its ``measure(ctx)`` is called with the same ``BenchContext`` (an open
lab: ``ctx.lab.open_notebook(cells)``, ``ctx.sizes``, ``ctx.repeats``, ``ctx.out_dir``) and the dict it returns
is merged into the JSON under its own keys. Results go to ``benchmarks/results/widgets.json``.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from _common import REPO, RESULTS_DIR, machine_info, write_results

sys.path.insert(0, str(REPO / "tests" / "browser"))
from harness import CHROMIUM, CHROMIUM_ARGS, LabSession, panel_point, real_errors, start_lab, stop_lab  # noqa: E402

ROOT = ".ptl-explorer[data-rendered='1']"
DAY_TOD = ".ptl-scatter[data-x='day_of_year'][data-y='time_of_day']"
BRUSH_BOXES = [(45, 14.5, 185, 5.5), (95, 20.5, 305, 2.5), (5, 23.5, 355, 0.5)]  # day of year, hour


@dataclass
class BenchContext:
    """What a widget benchmark gets: an open lab session, the sizes to try, where to put files."""

    lab: LabSession
    sizes: list[int]
    repeats: int
    out_dir: Path


@contextlib.contextmanager
def bench_context(sizes: list[int], repeats: int, keep: Path | None, prefix: str) -> Iterator[BenchContext]:
    """A JupyterLab server and a headless Chromium on it for one benchmark run, closed after."""
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory(prefix=prefix) as tmp:
        tmp = Path(tmp)
        server = start_lab(tmp / "lab")
        try:
            with sync_playwright() as p:
                browser = p.chromium.launch_persistent_context(
                    str(tmp / "profile"), executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS,
                    viewport={"width": 1400, "height": 1000})
                out_dir = keep or tmp / "out"
                out_dir.mkdir(parents=True, exist_ok=True)
                yield BenchContext(LabSession(server, browser, out_dir), sizes, repeats, out_dir)
                browser.close()
        finally:
            stop_lab(server)


def brush_to_kernel_ms(nb, panel: str, boxes, timeout_s: float = 120) -> list[float]:
    """Drag each (x0, y0, x1, y1) box (data units) over the scatter ``panel``; per box, the ms from the mouse
    button going up to the kernel's ``_sel_times`` list (appended to by a ``selected_ids`` observer the
    caller installed) growing (wall clock shared by this process and the kernel)."""
    page, out = nb.page, []
    for k, (x0, y0, x1, y1) in enumerate(boxes):
        ax, ay = panel_point(page, panel, x0, y0)
        bx, by = panel_point(page, panel, x1, y1)
        page.mouse.move(ax, ay)
        page.mouse.down()
        page.mouse.move(bx, by, steps=4)
        t0 = time.time()
        page.mouse.up()
        stamps = nb.wait_for(f"len(_sel_times) > {k} and _sel_times", timeout_s=timeout_s, interval_s=0.02)
        out.append((stamps[k] - t0) * 1000)
    return out


def measure_explorer(ctx: BenchContext, n: int) -> dict:
    nb = ctx.lab.open_notebook([
        "from ptl_widgets import SampleExplorer",
        "ex = SampleExplorer(df)\nex",
    ], name=f"bench_explorer_{n}.ipynb")
    nb.execute(
        "import sys, time\n"
        f"sys.path.insert(0, {str(REPO / 'tests' / 'browser')!r})\n"
        "from sample_data import sample_tables\n"
        f"cat, lab = sample_tables({n})\n"
        "df = cat.merge(lab.drop(columns=['session', 'lat', 'lon']), on='image_id')\n")
    nb.run_cell(0)
    first_ms = nb.run_cell(1, wait_for=ROOT, timeout_s=300)
    page = nb.page
    root = page.locator(ROOT)
    js_ms = float(root.get_attribute("data-render-ms"))
    drawn = int(page.locator(DAY_TOD).get_attribute("data-drawn"))
    nb.execute("_sel_times = []\nex.observe(lambda c: _sel_times.append(time.time()), 'selected_ids')")

    boxes = BRUSH_BOXES[: max(1, ctx.repeats)]
    brush_ms = brush_to_kernel_ms(nb, DAY_TOD, boxes)
    redraw_ms = float(root.get_attribute("data-draw-ms"))  # the redraw of every view after the last brush
    x0, y0, x1, y1 = boxes[-1]
    expected = nb.eval(f"int(((df.day_of_year >= {x0}) & (df.day_of_year <= {x1}) & (df.time_of_day >= {y1}) "
                       f"& (df.time_of_day <= {y0})).sum())")
    got = nb.eval("len(ex.selected_ids)")

    to_page = []
    for k in range(max(1, ctx.repeats)):
        where = f"cloud_cover >= {10 * (k + 1)}"
        count = nb.eval(f"int((df.eval({where!r})).sum())")
        t0 = time.perf_counter()
        nb.execute(f"ex.select({where!r})")
        page.wait_for_selector(f".ptl-explorer[data-selected='{count}']", timeout=120_000)
        to_page.append((time.perf_counter() - t0) * 1000)
    nb.screenshot(f"explorer_{n}", ".ptl-explorer")
    errors = real_errors(nb.console_errors)
    return {
        "n": n, "first_render_ms": round(first_ms, 1), "js_build_ms": round(js_ms, 1), "points_drawn": drawn,
        "brush_to_python_ms": round(statistics.median(brush_ms), 1), "brush_to_python_all_ms":
            [round(v, 1) for v in brush_ms], "brush_selected_ok": got == expected,
        "redraw_all_views_ms": round(redraw_ms, 1),
        "python_to_page_ms": round(statistics.median(to_page), 1), "console_errors": errors,
    }


def measure_labeltool(ctx: BenchContext, n: int) -> dict:
    """First render of a LabelTool page over an ``n``-image project (no image files: tiles without pictures)."""
    from sample_data import make_project

    project = make_project(ctx.out_dir / f"lt_{n}", n=n, n_images=0)
    nb = ctx.lab.open_notebook(["from ptl_widgets import LabelTool",
                                f"tool = LabelTool({str(project.root)!r})\ntool"],
                               name=f"bench_labeltool_{n}.ipynb")
    nb.run_cell(0)
    ms = nb.run_cell(1, wait_for=".ptl-labeltool[data-rendered='1']", timeout_s=300)
    nb.execute("import time\n_sel_times = []\ntool.observe(lambda c: _sel_times.append(time.time()), 'selected_ids')")
    box = nb.page.locator(".ptl-labeltool .ptl-tile").nth(1).bounding_box()
    nb.page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    nb.page.mouse.down()
    t0 = time.time()
    nb.page.mouse.up()
    stamps = nb.wait_for("_sel_times", timeout_s=60, interval_s=0.02)
    click_ms = (stamps[0] - t0) * 1000
    t0 = time.time()
    nb.page.locator(".ptl-labeltool .ptl-tag-input").fill("bench")
    nb.page.locator(".ptl-labeltool .ptl-add").click()
    nb.page.wait_for_selector(".ptl-labeltool[data-status^='saved']", timeout=60_000)
    save_ms = (time.time() - t0) * 1000
    return {"n": n, "first_render_ms": round(ms, 1), "click_to_python_ms": round(click_ms, 1),
            "tag_saved_shown_ms": round(save_ms, 1), "console_errors": real_errors(nb.console_errors)}


def chromium_version() -> str:
    try:
        return subprocess.run([str(CHROMIUM), "--version"], capture_output=True, text=True, timeout=30).stdout.strip()
    except OSError:
        return "unknown"


def browser_bench_args(doc: str, sizes: list[int], out_name: str, argv: list[str] | None) -> argparse.Namespace:
    """The flags every browser benchmark takes: photo counts, repeats, the results file, a screenshot folder."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=sizes)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=RESULTS_DIR / out_name)
    ap.add_argument("--keep", type=Path, default=None, help="folder to keep screenshots in")
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = browser_bench_args(__doc__, [1000, 10_000, 50_000], "widgets.json", argv)
    results: dict = {
        "benchmark": "widgets",
        "machine": machine_info(browser=chromium_version(), gpu="none (Chromium with SwiftShader; explorer draws "
                                                                 "with canvas 2D ImageData)"),
        "explorer": [], "labeltool": [],
    }
    with bench_context(args.sizes, args.repeats, args.keep, "ptl-bench-widgets-") as ctx:
        lab = ctx.lab
        for n in args.sizes:
            r = measure_explorer(ctx, n)
            print(f"explorer n={n:>6}: first render {r['first_render_ms']:8.1f} ms (js {r['js_build_ms']:.1f}),"
                  f" brush->python {r['brush_to_python_ms']:7.1f} ms, redraw {r['redraw_all_views_ms']:.1f} ms,"
                  f" python->page {r['python_to_page_ms']:7.1f} ms, drawn {r['points_drawn']},"
                  f" ok={r['brush_selected_ok']}", flush=True)
            results["explorer"].append(r)
            lab.close()
        for n in (1000, 10_000):
            r = measure_labeltool(ctx, n)
            print(f"labeltool n={n:>6}: first render {r['first_render_ms']:8.1f} ms, click->python "
                  f"{r['click_to_python_ms']:.1f} ms, tag saved+shown {r['tag_saved_shown_ms']:.1f} ms",
                  flush=True)
            results["labeltool"].append(r)
            lab.close()
        extra = REPO / "benchmarks" / "widgets_ii.py"
        if extra.exists():
            spec = importlib.util.spec_from_file_location("widgets_ii", extra)
            module = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(module)
            more = module.measure(ctx)
            lab.close()
            print("widgets_ii:", json.dumps(more, default=str)[:2000], flush=True)
            results.update(more)
    write_results(args.out, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
