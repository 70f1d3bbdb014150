"""The App in a real JupyterLab + Chromium: time to first full render and brush-to-all-views latency at 250, 1k and
10k photos.

Run from the repository root (needs /usr/bin/chromium, playwright and the built JS)::

    PYTHONPATH=. python3 benchmarks/app.py [--sizes 250 1000 10000] [--repeats 3] [--out FILE]

The projects are synthetic (``tests/browser/sample_data.make_app_project``: the sample tables of the widget
tests, a tiny 96x72 JPEG per photo as its "photo" and thumbnail, a chain-shaped alignment graph through the photos
in time order, one 96x72 panorama per session, no time-splatting model), not real 10k-photo projects. Measured,
per size (recorded, never asserted):

- ``first_render_ms``: from Lab's run-cell command to every part drawn: the App's root rendered (explorer, grid,
  player laid out) and the graph's first WebGL frame finished (page clock). The cell builds ``App(project)``,
  so it includes reading the tables, the graph layout (cached in graph/layout.parquet by an untimed first
  build), packing, the comm and drawing.
- ``python_build_s``: ``App(project)`` alone in the kernel (a second build, layout cached).
- ``brush_to_views_ms``: from the mouse button going up at the end of a brush in the explorer to the grid, the
  graph's node state and the scrubber's step list all showing the selection (page clock, median of repeats):
  the browser link, no kernel in between.
- ``brush_to_graph_frame_ms``: the same until the graph's next WebGL frame has been drawn (SwiftShader:
  software WebGL, so this is the slow part at 10k).
- ``brush_to_kernel_ms``: until every part's ``selected_ids`` in the kernel holds the brushed ids (wall clock).
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

from _common import REPO, machine_info, write_results
from widgets import bench_context, browser_bench_args, chromium_version

sys.path.insert(0, str(REPO / "tests" / "browser"))
from harness import panel_point, real_errors  # noqa: E402
from sample_data import make_app_project  # noqa: E402

DAY_TOD = ".ptl-app .ptl-scatter[data-x='day_of_year'][data-y='time_of_day']"
READY = ".ptl-app[data-rendered='1'] .ptl-graph canvas[data-frames]"
BOXES = [(45, 14.5, 185, 5.5), (95, 20.5, 305, 2.5), (5, 23.5, 355, 0.5), (125, 18.5, 245, 8.5)]

MARK = """() => {
  window.__ptlBrushT0 = performance.now();
  window.__ptlFrames0 = Number(document.querySelector('.ptl-app .ptl-graph canvas').dataset.frames || 0);
}"""

WAIT_VIEWS = """([n]) => new Promise((resolve) => {
  const q = (s) => document.querySelector(s);
  const frames0 = window.__ptlFrames0;
  let views = null;
  const check = () => {
    const now = performance.now() - window.__ptlBrushT0;
    const ok = q(`.ptl-app .ptl-labeltool[data-selected='${n}']`) && q(`.ptl-app .ptl-graph[data-highlighted='${n}']`)
      && q(`.ptl-app .ptl-scrub[data-selected='${n}']`) && q(`.ptl-app .ptl-explorer[data-selected='${n}']`);
    if (ok && views === null) views = now;
    const frames = Number(q('.ptl-app .ptl-graph canvas').dataset.frames || 0);
    if (views !== null && frames > frames0) return resolve([views, now]);
    if (now > 120000) return resolve([views, null]);
    requestAnimationFrame(check);
  };
  check();
})"""


def measure(lab, out_dir: Path, n: int, repeats: int) -> dict:
    t0 = time.perf_counter()
    project = make_app_project(out_dir / f"app_{n}", n=n)
    make_s = time.perf_counter() - t0
    labels = project.read("labels")
    nb = lab.open_notebook(["from ptl_widgets import App",
                            f"app = App({str(project.root)!r})\napp"], name=f"bench_app_{n}.ipynb")
    nb.execute(f"import time\nfrom ptl_widgets import App\n_t = time.time(); App({str(project.root)!r}); "
               "_first_build = time.time() - _t", timeout_s=900)  # computes and caches the graph layout
    nb.run_cell(0)
    first_ms = nb.run_cell(1, wait_for=READY, timeout_s=900)
    build_s = nb.eval("(lambda t: (App(app.project), time.time() - t)[1])(time.time())", timeout_s=900)
    page = nb.page
    page.wait_for_timeout(1500)
    # the kernel's side: when each part's selected_ids last changed (wall clock, shared with this process)
    nb.execute("_changed = {}\nfor _w in app.parts:\n    _w.observe(lambda c: _changed.__setitem__(id(c['owner']),"
               " time.time()), 'selected_ids')")
    views_ms, frame_ms, kernel_ms, ok = [], [], [], True
    for k in range(max(1, repeats)):
        x0, y0, x1, y1 = BOXES[k % len(BOXES)]
        expected = int(((labels.day_of_year >= x0) & (labels.day_of_year <= x1) & (labels.time_of_day >= y1)
                        & (labels.time_of_day <= y0)).sum())
        ax, ay = panel_point(page, DAY_TOD, x0, y0)
        bx, by = panel_point(page, DAY_TOD, x1, y1)
        page.mouse.move(ax, ay)
        page.mouse.down()
        page.mouse.move(bx, by, steps=4)
        nb.execute("_changed.clear()")
        page.evaluate(MARK)
        wall0 = time.time()
        page.mouse.up()
        views, frame = page.evaluate(WAIT_VIEWS, [expected])
        nb.wait_for(f"all(len(w.selected_ids) == {expected} for w in app.parts) and len(_changed) == 5",
                    timeout_s=300, interval_s=0.05)
        kernel_ms.append((nb.eval("max(_changed.values())") - wall0) * 1000)
        ok &= views is not None and frame is not None
        if views is not None:
            views_ms.append(views)
        if frame is not None:
            frame_ms.append(frame)
        page.wait_for_timeout(500)
    nb.screenshot(f"app_{n}", ".ptl-app")
    med = lambda v: round(statistics.median(v), 1) if v else None  # noqa: E731
    return {"n": n, "sessions": int(project.read("catalog")["session"].nunique()), "make_project_s": round(make_s, 1),
            "first_build_s_with_layout": round(nb.eval("_first_build"), 2), "python_build_s": round(build_s, 2),
            "first_render_ms": round(first_ms, 1), "brush_to_views_ms": med(views_ms),
            "brush_to_views_all_ms": [round(v, 1) for v in views_ms],
            "brush_to_graph_frame_ms": med(frame_ms), "brush_to_graph_frame_all_ms": [round(v, 1) for v in frame_ms],
            "brush_to_kernel_ms": med(kernel_ms), "brush_to_kernel_all_ms": [round(v, 1) for v in kernel_ms],
            "all_views_agreed": ok, "console_errors": real_errors(nb.console_errors)}


def main(argv: list[str] | None = None) -> int:
    args = browser_bench_args(__doc__, [250, 1000, 10_000], "app.json", argv)
    results: dict = {
        "benchmark": "app",
        "machine": machine_info(browser=chromium_version(), gpu="none (Chromium with SwiftShader: software WebGL)"),
        "data": "synthetic: sample_data.make_app_project (tiny JPEG photos and panoramas, chain graph, no model)",
        "app": [],
    }
    with bench_context(args.sizes, args.repeats, args.keep, "ptl-bench-app-") as ctx:
        for n in args.sizes:
            t0 = time.perf_counter()
            r = measure(ctx.lab, ctx.out_dir, n, args.repeats)
            r["wall_s"] = round(time.perf_counter() - t0, 1)
            print(f"app n={n:>6}: first render {r['first_render_ms']:9.1f} ms, build {r['python_build_s']:.2f} s,"
                  f" brush->views {r['brush_to_views_ms']} ms, ->graph frame {r['brush_to_graph_frame_ms']} ms,"
                  f" ->kernel {r['brush_to_kernel_ms']} ms, agreed={r['all_views_agreed']}", flush=True)
            results["app"].append(r)
            ctx.lab.close()
    write_results(args.out, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
