"""One viridis for every widget: js/lib/colors.ts (run under node) against matplotlib's table (OpenCV's copy),
the explorer's lookup table against the graph's shader function, and no other colour table in js/."""

from __future__ import annotations

import re

import numpy as np
import pandas as pd
import pytest

from tests.test_widgets_scrubber import REPO, _bundle, _node


def matplotlib_viridis() -> np.ndarray:
    """matplotlib's viridis as (256, 3) sRGB 0-255 (OpenCV ships the same table)."""
    cv2 = pytest.importorskip("cv2")
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8).reshape(-1, 1), cv2.COLORMAP_VIRIDIS)
    return lut[:, 0, ::-1].astype(np.float64)


def glsl_viridis(source: str, t: np.ndarray) -> np.ndarray:
    """The GLSL ``viridis(t)`` of ``VIRIDIS_GLSL`` evaluated in NumPy (0-1 RGB), reading only its source."""
    stops = np.array([[float(v) for v in m.split(",")] for m in re.findall(r"vec3\(([-0-9.,e]+)\)", source)])
    scale = float(re.search(r"clamp\(t, 0\.0, 1\.0\) \* ([0-9.]+);", source).group(1))
    last = float(re.search(r"min\(floor\(x\), ([0-9.]+)\)", source).group(1))
    x = np.clip(t, 0, 1) * scale
    i = np.minimum(np.floor(x), last).astype(int)
    f = (x - i)[:, None]
    return stops[i] * (1 - f) + stops[i + 1] * f


@pytest.fixture(scope="module")
def colors(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("colors")
    module = _bundle(tmp, "js/lib/colors.ts")
    t = np.linspace(0, 1, 257).tolist()
    out = _node(tmp, module, """
const lut = Array.from(m.VIRIDIS, (w) => [w & 255, (w >>> 8) & 255, (w >>> 16) & 255]);
console.log(JSON.stringify({ lut, rgb: inp.map((t) => m.viridisRgb(t)), css: inp.map((t) => m.viridisCss(t)),
  glsl: m.VIRIDIS_GLSL, gradient: m.viridisGradient(), stops: m.VIRIDIS_STOPS }));""", t)
    return {k: (np.array(v) if k in ("lut", "rgb", "stops") else v) for k, v in out.items()} | {"t": np.array(t)}


def test_the_one_viridis_is_matplotlibs(colors):
    truth = matplotlib_viridis()
    assert colors["lut"].shape == (256, 3)
    assert np.abs(colors["lut"] - truth).max() <= 2  # interpolated stops, rounded: within 2/255 everywhere
    assert colors["lut"][0].tolist() == [68, 1, 84] and colors["lut"][255].tolist() == [253, 231, 37]


def test_explorer_points_graph_nodes_and_legends_colour_a_value_alike(colors):
    t = colors["t"]
    explorer = colors["lut"][np.round(t * 255).astype(int)]  # js/explorer.ts: VIRIDIS[round(t * 255)]
    graph = glsl_viridis(colors["glsl"], t) * 255  # js/lib/graph_render.ts: the node shader's viridis(t)
    # the shader and viridisRgb are one function; the lookup table only adds its 1/255 quantisation of t
    np.testing.assert_allclose(graph, colors["rgb"], atol=1e-3)
    assert np.abs(explorer - graph).max() <= 2
    # the legends (CSS) round the same function
    css = np.array([[int(v) for v in re.findall(r"\d+", c)] for c in colors["css"]])
    assert np.abs(css - colors["rgb"]).max() <= 0.5
    assert len(re.findall(r"rgb\(", colors["gradient"])) == len(colors["stops"])


def test_a_date_maps_to_the_same_ramp_position_in_both_widgets():
    """The graph ramps days since the first capture, the explorer milliseconds since 1970: same t."""
    from ptl_widgets._util import pack_column
    from ptl_widgets.graphview import label_values

    times = pd.Series(pd.to_datetime(["2023-03-01 08:00", "2023-07-19 17:45", None, "2024-02-29 12:30"], utc=True))
    values, _, (lo, hi) = label_values(times)
    t_graph = (values - lo) / (hi - lo)
    ms = np.frombuffer(pack_column(times)["data"], "<f8")
    t_explorer = (ms - np.nanmin(ms)) / (np.nanmax(ms) - np.nanmin(ms))
    np.testing.assert_allclose(t_graph, t_explorer, atol=1e-6)
    assert np.isnan(t_graph[2]) and np.isnan(t_explorer[2])


def test_no_other_colour_table_in_the_front_ends():
    js = REPO / "js"
    for path in sorted(js.rglob("*.ts")):
        if path.name == "colors.ts":
            continue
        text = path.read_text()
        assert not re.search(r"(const|let|function)\s+\w*viridis", text, re.I), f"{path}: a second viridis"
        triples = r"(\[\s*[\d.]+,\s*[\d.]+,\s*[\d.]+\s*\],\s*){4,}"  # a colour table, 0-255 or 0-1
        assert not re.search(triples, text), f"{path}: an RGB table outside js/lib/colors.ts"
    assert 'import { VIRIDIS_GLSL } from "./colors";' in (js / "lib" / "graph_render.ts").read_text()
    for widget in ("explorer.ts", "graphview.ts"):
        text = (js / widget).read_text()
        assert re.search(r'import \{[^}]*\bviridisGradient\b[^}]*\} from "./lib/colors"', text), widget
