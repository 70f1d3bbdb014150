"""Widgets II speed in a real JupyterLab + Chromium: AlignmentGraphView and SplatScrubber.

Called by ``benchmarks/widgets.py`` as ``measure(ctx)`` (its ``BenchContext``: an open ``ctx.lab``,
``ctx.repeats``, ``ctx.out_dir``); the returned dict is merged into ``benchmarks/results/widgets.json`` under the
keys ``graph`` and ``scrubber``. Run alone it starts its own lab and writes ``benchmarks/results/widgets_ii.json``::

    PYTHONPATH=. python3 benchmarks/widgets_ii.py [--graph-sizes 1000 10000] [--splat-sizes 20000 100000]

Measured (recorded, never asserted; the browser renders WebGL in software, SwiftShader, on 2 shared cores):

Graph, per node count (a k-nearest-neighbour alignment graph, about 10 verified edges per node, so 10k nodes
have about 100k edges; fewest-hops tree from node 0):
- ``layout_s``: the force layout in Python (cached in graph/layout.parquet; done once before the render);
- ``first_render_ms``: from Lab's run-cell command to the first finished WebGL frame (page clock): building
  the arrays in Python, the comm, decoding, buffer upload and the draw;
- ``js_render_ms``: the part in the widget's render() up to the first finished frame;
- ``redraw_ms``: one full redraw, median of ``repeats``; ``redraw_while_panning_ms``: one redraw while the
  view moves (above 20k non-tree edges those are skipped until the view is still for 200 ms).

Scrubber, per Gaussian count (half reflectance, half shading Gaussians of a random model, sigma 1-5 canvas px)
at 512x384: ``frame_ms`` median (and all) of frames across a day, each finished with a pixel read, and
``python_frame_ms``: the torch renderer for the same view (the fallback path), for comparison.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
from _common import REPO, RESULTS_DIR, machine_info, write_results

sys.path.insert(0, str(REPO / "tests" / "browser"))

GRAPH_CANVAS = ".ptl-graph canvas[data-frames]"
SCRUB_CANVAS = ".ptl-scrub canvas[data-frames]"


def knn_graph_project(root: Path, n: int, k: int = 18, seed: int = 0):
    """A project folder holding a k-NN alignment graph of ``n`` images (registration + graph/edges)."""
    from scipy.spatial import cKDTree

    from ptl_core.project import Project, atomic_write_parquet
    from ptl_core.registration.graph_arrays import graph_from_tables

    rng = np.random.default_rng(seed)
    pts = rng.uniform(size=(n, 2))
    _, nb = cKDTree(pts).query(pts, k + 1)
    a, b = np.repeat(np.arange(n), k), nb[:, 1:].ravel()
    pairs = np.unique(np.c_[np.minimum(a, b), np.maximum(a, b)], axis=0)
    images = root / "photos"
    images.mkdir(parents=True, exist_ok=True)
    proj = Project.create(root / "proj", images)
    reg = pd.DataFrame({"image_id": np.arange(n, dtype=np.int64), "image": [f"img_{i:05d}.jpg" for i in range(n)],
                        "session": np.arange(n) // 4, "reference": "img_00000.jpg"})
    edges = pd.DataFrame({"image_id1": pairs[:, 0], "image_id2": pairs[:, 1],
                          "inliers": rng.integers(20, 600, len(pairs))})
    g = graph_from_tables(reg, edges)  # no in_tree column: the fewest-hops tree is computed
    edges["in_tree"] = g.in_tree
    reg["registered"] = g.hops >= 0
    reg["hops"] = g.hops
    proj.write("registration", reg)
    atomic_write_parquet(edges, proj.graph_dir / "edges.parquet")
    return proj, len(edges)


def graph_redraw_ms(page, n: int, canvas: str = GRAPH_CANVAS) -> tuple[list[float], list[float]]:
    """``n`` zoom steps of the graph view's canvas, each drawn and finished (page clock, ms): in full, then
    with the level of detail it uses while the user pans or zooms."""
    redraw_js = """([n, lod, sel]) => {
        const r = document.querySelector(sel).ptlGraph, out = [];
        r.interacting = lod;
        for (let i = 0; i < n; i++) { const t = performance.now(); r.scale *= 1.01; r.draw(); r.finish();
                                      out.push(performance.now() - t); }
        r.interacting = false;
        return out; }"""
    return page.evaluate(redraw_js, [n, False, canvas]), page.evaluate(redraw_js, [n, True, canvas])


def measure_graph(ctx, n: int) -> dict:
    from ptl_core.registration.graph_arrays import cached_layout

    proj, n_edges = knn_graph_project(ctx.out_dir / f"graph_{n}", n)
    t0 = time.perf_counter()
    cached_layout(proj)
    layout_s = time.perf_counter() - t0
    nb = ctx.lab.open_notebook(["from ptl_widgets.graphview import AlignmentGraphView",
                                f"view = AlignmentGraphView({str(proj.root)!r})\nview"],
                               name=f"bench_graph_{n}.ipynb")
    nb.run_cell(0)
    first_ms = nb.run_cell(1, wait_for=GRAPH_CANVAS, timeout_s=300)
    js_ms = nb.wait_for("view.render_ms", timeout_s=60)
    redraw, redraw_lod = graph_redraw_ms(nb.page, max(3, ctx.repeats))
    nb.screenshot(f"graph_{n}", ".ptl-graph")
    from harness import real_errors

    return {"nodes": n, "edges": n_edges, "layout_s": round(layout_s, 2), "first_render_ms": round(first_ms, 1),
            "js_render_ms": round(float(js_ms), 1), "redraw_ms": round(statistics.median(redraw), 1),
            "redraw_all_ms": [round(v, 1) for v in redraw],
            "redraw_while_panning_ms": round(statistics.median(redraw_lod), 1),
            "console_errors": real_errors(nb.console_errors)}


def measure_scrubber(ctx, n: int) -> dict:
    nb = ctx.lab.open_notebook([
        "import time\nfrom tests.test_widgets_scrubber import random_model\n"
        "from ptl_widgets.scrubber import SplatScrubber\n"
        f"model = random_model(n_refl={n // 2}, n_shade={n - n // 2}, height=384, width=512, seed=1)",
        "s = SplatScrubber(model, long_side=512, lat=46.52, lon=6.63, utc_offset_min=60, view='image',\n"
        "                  time_range=('2024-01-01', '2024-12-31'))\ns",
    ], name=f"bench_scrubber_{n}.ipynb")
    nb.run_cell(0, timeout_s=300)
    first_ms = nb.run_cell(1, wait_for=SCRUB_CANVAS, timeout_s=300)
    precision = nb.wait_for("s.webgl", timeout_s=60)
    frames = nb.page.eval_on_selector(SCRUB_CANVAS, "(el, n) => el.ptlScrubber.bench(n)", max(3, ctx.repeats))
    size = nb.eval("[s.spec['out_size'][1], s.spec['out_size'][0]]")
    py_ms = nb.eval("(lambda t0: (s.render(), (time.perf_counter() - t0) * 1000)[1])(time.perf_counter())",
                    timeout_s=300)
    nb.screenshot(f"scrubber_{n}", ".ptl-scrub")
    from harness import real_errors

    return {"gaussians": n, "size": size, "webgl": precision, "first_render_ms": round(first_ms, 1),
            "frame_ms": round(statistics.median(frames), 1), "frame_all_ms": [round(v, 1) for v in frames],
            "python_frame_ms": round(float(py_ms), 1), "console_errors": real_errors(nb.console_errors)}


def measure(ctx, graph_sizes=(1000, 10_000), splat_sizes=(20_000, 100_000)) -> dict:
    """Both widgets' numbers (see the module docstring), printed as they come."""
    out: dict = {"graph": [], "scrubber": []}
    for n in graph_sizes:
        r = measure_graph(ctx, n)
        print(f"graph n={n:>6} ({r['edges']} edges): layout {r['layout_s']:.2f} s, first render "
              f"{r['first_render_ms']:.0f} ms (js {r['js_render_ms']:.0f}), redraw {r['redraw_ms']:.1f} ms "
              f"({r['redraw_while_panning_ms']:.1f} ms while panning)", flush=True)
        out["graph"].append(r)
        ctx.lab.close()
        ctx.lab.pages.clear()
    for n in splat_sizes:
        r = measure_scrubber(ctx, n)
        print(f"scrubber {n:>6} gaussians {r['size'][0]}x{r['size'][1]} ({r['webgl']}): frame {r['frame_ms']:.0f} ms "
              f"(python torch {r['python_frame_ms']:.0f} ms), first render {r['first_render_ms']:.0f} ms", flush=True)
        out["scrubber"].append(r)
        ctx.lab.close()
        ctx.lab.pages.clear()
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--graph-sizes", type=int, nargs="+", default=[1000, 10_000])
    ap.add_argument("--splat-sizes", type=int, nargs="+", default=[20_000, 100_000])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", type=Path, default=RESULTS_DIR / "widgets_ii.json")
    ap.add_argument("--keep", type=Path, default=None, help="folder to keep screenshots in")
    args = ap.parse_args(argv)
    from widgets import bench_context, chromium_version

    results = {"benchmark": "widgets_ii",
               "machine": machine_info(browser=chromium_version(),
                                       gpu="none (Chromium WebGL2 on SwiftShader, software)")}
    with bench_context([], args.repeats, args.keep, "ptl-bench-widgets-ii-") as ctx:
        results.update(measure(ctx, args.graph_sizes, args.splat_sizes))
    write_results(args.out, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
