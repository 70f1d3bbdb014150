"""Write the notebooks of pocket-timelapse from the cell sources below (run: python3 notebooks/_make_notebooks.py).

The notebooks are generated so that they stay reviewable (this file diffs like code) and regenerable; the
.ipynb files are committed without outputs, with deterministic cell ids, so regenerating an unchanged file
changes nothing (tests/test_binder.py checks that). Every notebook starts with the same parameter cell (where
the demo project is: ``PTL_PROJECT`` or ``PTL_DEMO_DIR``, else ``../demo``) and the same cell that builds the
demo when it is missing, so any one of them can be opened first.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = Path(__file__).resolve().parent

# -- cells shared by every notebook ---------------------------------------------------------------------------

SETUP = '''\
# Parameters: where the demo project is and how big it is. Sizes are small so CI runs every notebook in
# minutes; raise them to see more (the demo preset has 60 sessions).
import os
from pathlib import Path

# COLMAP logs several lines per image through glog; keep warnings and errors only.
os.environ.setdefault("GLOG_minloglevel", "2")

SESSIONS = int(os.environ.get("PTL_DEMO_SESSIONS", "12"))  # sessions of the synthetic demo
{params}
if os.environ.get("PTL_PROJECT"):  # `ptl run --demo DIR --lab` sets this to DIR/project
    PROJECT_DIR = Path(os.environ["PTL_PROJECT"]).expanduser().resolve()
    DEMO_DIR = PROJECT_DIR.parent
else:
    DEMO_DIR = Path(os.environ.get("PTL_DEMO_DIR", Path.cwd().parent / "demo")).expanduser().resolve()
    PROJECT_DIR = DEMO_DIR / "project"
print(f"demo folder: {{DEMO_DIR}}\\nproject:     {{PROJECT_DIR}}")'''

BUILD = '''\
# Build the demo project once (synthetic photos -> ingest -> labels -> register -> stitch -> time-lapse);
# every later run, and every other notebook, finds it complete and reuses it. Each step is resumable, so an
# interrupted build continues where it stopped. No time splatting here: notebook 04 trains its own model.
from ptl_core.pipeline import demo_project

# with PTL_PROJECT set (`ptl run ... --lab`) the project is there already unless it is a demo to resume
project = demo_project(DEMO_DIR, sessions=SESSIONS, build=not os.environ.get("PTL_PROJECT"),
                       project_dir=PROJECT_DIR)
PHOTOS_DIR = project.images_dir.parent  # the synthetic data set: images/, truth.parquet, scene.json'''

HELPERS = '''\
# Small display helpers: pictures go into the notebook as base64 JPEG/GIF, so they are shown, not linked.
import base64
import io

import numpy as np
from IPython.display import HTML, display
from PIL import Image


def to_uint8(image: np.ndarray) -> np.ndarray:
    """uint8 as is; floats in [0, 1] (sRGB) scaled."""
    if image.dtype == np.uint8:
        return image
    return np.round(np.clip(image, 0, 1) * 255).astype(np.uint8)


def image_tag(image: np.ndarray, width: int = 320, fmt: str = "JPEG") -> str:
    pic = Image.fromarray(to_uint8(image))
    if pic.width > 2 * width:  # twice the shown width is sharp on high-DPI screens; more only bloats the file
        pic = pic.resize((2 * width, max(1, round(pic.height * 2 * width / pic.width))), Image.LANCZOS)
    buf = io.BytesIO()
    pic.save(buf, fmt, quality=90)
    data = base64.b64encode(buf.getvalue()).decode()
    return f'<img src="data:image/{fmt.lower()};base64,{data}" style="width:{width}px;margin:2px">'


def show_row(images, titles=(), width: int = 240) -> None:
    """Pictures side by side with a caption under each."""
    titles = list(titles) + [""] * (len(images) - len(titles))
    cells = "".join(f'<figure style="display:inline-block;margin:2px;text-align:center">{image_tag(im, width)}'
                    f'<figcaption style="font-size:11px">{t}</figcaption></figure>'
                    for im, t in zip(images, titles, strict=True))
    display(HTML(f"<div>{cells}</div>"))


def show_animation(frames, fps: float = 4.0, width: int = 480) -> None:
    """An animated GIF of uint8/float frames, inline."""
    buf = io.BytesIO()
    pics = [Image.fromarray(to_uint8(f)) for f in frames]
    pics[0].save(buf, "GIF", save_all=True, append_images=pics[1:], duration=int(1000 / fps), loop=0)
    display(HTML(f'<img src="data:image/gif;base64,{base64.b64encode(buf.getvalue()).decode()}" '
                 f'style="width:{width}px">'))'''

ENV = '''\
import sys

import ptl_core

print(f"python: {sys.executable}")
print(f"ptl_core: {Path(ptl_core.__file__).resolve().parent}")'''


def common(params: str = "", helpers: bool = True) -> list:
    cells = [new_code_cell(SETUP.format(params=params)), new_code_cell(BUILD)]
    if helpers:
        cells.append(new_code_cell(HELPERS))
    return cells


def md(text: str):
    return new_markdown_cell(text.strip("\n"))


def code(text: str):
    return new_code_cell(text.strip("\n"))


# -- 01 quickstart --------------------------------------------------------------------------------------------

QUICKSTART = [
    md("""
# Pocket time-lapse: quickstart

Casual hand-held phone photos of one place, taken over months, become a registered panoramic time-lapse
(paper *Pocket Time-Lapse*). This notebook runs the whole pipeline on the bundled demo data -- a synthetic
street scene photographed in a few sessions over a year, with exact ground truth -- and shows each result:
the samples in the **explorer**, the **alignment graph**, the **panoramas** and the **time-lapse** video,
starting with the **App**, which puts them together.

The same pipeline from a terminal: `ptl run --demo demo` (or `./demo.sh`). The next notebooks go deeper:
`02_registration` (the alignment graph against the baselines), `03_explore_label_filter`,
`04_time_splatting` and `05_your_own_photos`.
"""),
    *common(),
    code(ENV),
    md("""
## The app

`App(project)` is the whole loop in one view: the **sample explorer** and the **label tool** side by side, the
**alignment graph** and the **time-lapse player** (with the time-splatting scrubber where a model is trained)
below. They share **one selection**: brush a pattern in the explorer and the same photos are selected in the
grid, highlighted in the graph and listed as the player's steps; select in the grid or the graph and the others
follow. Type a filter (`cloud_cover < 30 and 12 <= time_of_day <= 17`) in the box at the top, tag what you see
(saved at once to `user_labels.parquet`, and shown in the explorer's histograms), press play.
The same page outside JupyterLab: `ptl app PROJECT` (served by Voila on 127.0.0.1).
"""),
    code('''
from ptl_widgets import App

app = App(project)
app
'''),
    code('''
# The selection is one set of image ids, the same in every part, from Python as from the page.
app.select("sun_altitude > 10 and cloud_cover < 50")
print(f"{len(app.selected_ids)} photos selected; the player steps through "
      f"{len(app.scrubber.steps)} sessions; the graph highlights {len(app.graph.selected_ids)} nodes")
'''),
    md("""
## The samples

`ptl_core.filters.sample_table` joins everything known per image: the catalog (capture time, GPS, camera),
the computed labels (sun position by pvlib, calendar, cloud cover) and the registration status.
"""),
    code('''
from ptl_core.filters import sample_table

samples = sample_table(project)
print(f"{len(samples)} images in {samples['session'].nunique()} sessions, "
      f"{samples['time'].min():%Y-%m-%d} to {samples['time'].max():%Y-%m-%d}; "
      f"{int(samples['registered'].sum())} registered")
samples[["image", "session", "is_primary", "time", "sun_azimuth", "sun_altitude", "cloud_cover",
         "registered"]].head(8)
'''),
    md("""
The **SampleExplorer** links day of year x time of day, sun azimuth x altitude, the session time line and a
histogram per label. Brush (drag a box) in any view to select in all of them; the selection comes back to
Python as `explorer.selected`.
"""),
    code('''
from ptl_widgets import SampleExplorer

explorer = SampleExplorer(project)
explorer
'''),
    code('''
# Selecting from Python works the same way (the expression language of ptl_core.filters).
picked = explorer.select("sun_altitude > 10 and cloud_cover < 50")
print(f"{len(picked)} images with the sun up and few clouds")
explorer.selected[["image", "session", "sun_altitude", "cloud_cover"]].head()
'''),
    md("""
## The alignment graph

Every image is registered to one reference image through a graph of verified homographies (paper Sec. 4):
sessions that do not look like the reference (night, snow, construction) reach it through sessions in
between. Node colour is the capture date; each tree edge's width is how many images' paths use it. Click a
node to see its path to the reference and the image warped onto it.
"""),
    code('''
from ptl_widgets import AlignmentGraphView

print((project.graph_dir / "summary.txt").read_text())
graph_view = AlignmentGraphView(project)
graph_view
'''),
    md("""
## The panoramas

One panorama per session, all on the same canvas (the reference image's plane), so they line up pixel for
pixel.
"""),
    code('''
from ptl_core.images import read_image

panoramas = project.read("panoramas").sort_values("time")
show = panoramas.iloc[np.linspace(0, len(panoramas) - 1, min(4, len(panoramas))).round().astype(int)]
show_row([read_image(PROJECT_DIR / f) for f in show["file"]],
         [f"session {s}, {t:%Y-%m-%d %H:%M}" for s, t in zip(show["session"], show["time"], strict=True)], width=300)
'''),
    md("""
## The time-lapse

The panoramas in time order, each frame a Gaussian-weighted blend of its neighbours in time (linear light,
weighted by coverage).
"""),
    code('''
from IPython.display import Video

video = PROJECT_DIR / "timelapse.mp4"
print(f"{video}: {video.stat().st_size / 1e6:.2f} MB")
Video(str(video), embed=True, width=640, html_attributes="controls autoplay loop muted")
'''),
]

# -- 02 registration ------------------------------------------------------------------------------------------

REGISTRATION = [
    md("""
# Registration: the alignment graph against the baselines

The paper's Figure 3 on the demo data. Three strategies register every image to one reference, all on the
same verified homographies (COLMAP SIFT matching, two-view verification):

* **all-to-one** -- every session's primary directly to the reference's: sessions that look too different
  (night, snow, construction) cannot be registered;
* **sequential** -- each primary to the previous registered session's, chaining homographies: errors add
  up along the chain (drift);
* **graph** -- shortest paths through the alignment graph of all verified pairs (paper Sec. 4).

The synthetic demo knows the true homography of every photo (`DEMO/photos/truth.parquet`), so the errors
below are measured, in reference-image pixels: for each image, the largest distance between where its four
corners land with the estimated and with the true homography.
"""),
    *common(params='STRATEGIES = ("graph", "all-to-one", "sequential")'),
    code('''
# Each strategy runs in its own scratch project beside the demo (a copy of the catalog and of the COLMAP
# database, so features and matches are reused and the demo project itself is not changed). Joint refinement
# is left off so the strategies are compared as they are; the demo project's own registration (graph with
# refinement) is scored too.
import shutil
import time

import pandas as pd

from ptl_core.pipeline import Pipeline
from ptl_core.project import Project
from ptl_core.registration import register

compare_dir = DEMO_DIR / "strategies"
tables, summaries = {}, {}
for strategy in STRATEGIES:
    root = compare_dir / strategy
    scratch = Project(root) if (root / "project.json").is_file() else Project.create(root, project.images_dir)
    scratch.write("catalog", project.read("catalog"))
    if not scratch.colmap_db.exists():
        shutil.copy2(project.colmap_db, scratch.colmap_db)
    options = Pipeline().registration
    options.strategy = strategy
    options.refine.enabled = False
    t0 = time.perf_counter()
    result = register(scratch, options)
    tables[strategy] = result.table
    summaries[strategy] = f"{time.perf_counter() - t0:.1f} s: " + result.summary().splitlines()[0]
tables["graph + refinement"] = project.read("registration")
for name, text in summaries.items():
    print(f"{name:>11}  {text}")
'''),
    code('''
# Each image's error against the truth (ptl_core.synthetic.truth: the largest distance between where its
# corners land with the estimated and with the true homography), NaN where unregistered.
from ptl_core.synthetic.truth import registration_errors

truth = pd.read_parquet(PHOTOS_DIR / "truth.parquet")
catalog = project.read("catalog")
sessions = catalog.groupby("session")["time"].min()
rows = []
for name, table in tables.items():
    per_image = table.assign(error=registration_errors(table, truth, sizes=catalog)["error"].to_numpy())
    rows.append(per_image.assign(strategy=name))
results = pd.concat(rows, ignore_index=True)
summary = results.groupby("strategy", sort=False).agg(
    images_registered=("registered", "sum"),
    sessions_registered=("session", lambda s: results.loc[s.index].query("registered")["session"].nunique()),
    median_error_px=("error", "median"),
    p90_error_px=("error", lambda e: e.quantile(0.9)),
    max_error_px=("error", "max"))
summary.insert(1, "images", len(catalog))
summary.insert(3, "sessions", len(sessions))
summary.round(2)
'''),
    md("""
### Registered sessions

Which sessions each strategy registers (a session counts when its primary is registered), against the
capture date and what the truth says about the conditions.
"""),
    code('''
import plotly.express as px

primaries = results[results["is_primary"]].merge(sessions.rename("date"), left_on="session", right_index=True)
conditions = truth[truth["is_primary"]].set_index("session")[["night", "snow", "cloud_cover"]]
primaries = primaries.join(conditions, on="session")
primaries["condition"] = np.select([primaries["night"], primaries["snow"]], ["night", "snow"], "day")
fig = px.scatter(primaries, x="date", y="strategy", color="registered", symbol="condition",
                 color_discrete_map={True: "#2a9d8f", False: "#e63946"},
                 hover_data=["session", "cloud_cover", "error"], height=320,
                 title="Sessions registered by each strategy")
fig.update_traces(marker_size=12)
fig.show()
'''),
    md("""
### Error and drift

Error of every registered image against its session's capture date. The sequential chain drifts: its
error grows with the number of sessions chained since the reference, while the graph's stays flat.
"""),
    code('''
registered = results[results["registered"]].merge(sessions.rename("date"), left_on="session", right_index=True)
fig = px.strip(registered, x="date", y="error", color="strategy", log_y=True, height=380,
               hover_data=["image", "session", "hops"],
               labels={"error": "corner error (reference px)"}, title="Registration error vs ground truth")
fig.show()

# Each strategy has its own reference (the baselines use the first session's primary).
reference_session = {name: int(catalog.loc[catalog["image"] == t["reference"].iloc[0], "session"].iloc[0])
                     for name, t in tables.items()}
drift = registered[registered["is_primary"]].assign(
    sessions_from_reference=lambda d: (d["session"] - d["strategy"].map(reference_session)).abs())
fig = px.line(drift.sort_values("sessions_from_reference"), x="sessions_from_reference", y="error",
              color="strategy", markers=True, log_y=True, height=360,
              labels={"error": "primary's corner error (px)",
                      "sessions_from_reference": "sessions away from the reference"},
              title="Drift: error of each session's primary against its distance from the reference")
fig.show()
'''),
    md("""
### The graph visualizer

The demo project's alignment graph (the `graph` strategy with joint refinement): click a node for its path
to the reference; `graph_view.selected` returns the rows of what is selected in the browser.
"""),
    code('''
from ptl_widgets import AlignmentGraphView

graph_view = AlignmentGraphView(project, color_by="session")
graph_view
'''),
    code('''
# The same graph as arrays, in Python: how far images are from the reference and the busiest edges.
from ptl_core.registration.graph_arrays import load_graph

graph = load_graph(project)
print(f"{graph.n_nodes} nodes, {graph.n_edges} verified edges, {int(graph.in_tree.sum())} on the tree")
fig = px.histogram(x=graph.hops[graph.hops >= 0], nbins=int(graph.hops.max()) + 1, height=300,
                   labels={"x": "hops to the reference"}, title="Path lengths in the shortest-path tree")
fig.show()
'''),
]

# -- 03 explore, label, filter --------------------------------------------------------------------------------

EXPLORE = [
    md("""
# Explore, label and filter

Casual captures are *convenience samples* (paper Sec. 5): people take photos when they pass by, so the
samples cluster at some times of day and some seasons and leave others empty. This notebook shows where
the demo's samples are, labels some of them (in the LabelTool and from Python), and makes a time-lapse of
one phenomenon only, with the filter language shared by the widgets, `ptl timelapse --where` and
`ptl_core.timelapse`.
"""),
    *common(params='FILTER = "sun_altitude > 5 and cloud_cover < 40 and 11 <= time_of_day <= 18"  '
                   '# sunny afternoons'),
    md("""
## Convenience-sampling patterns

Day of year x time of day, and sun azimuth x altitude, with the sun's possible positions at this place over
the year drawn behind (pvlib, hourly): what the captures cover of what could have been captured.
"""),
    code('''
import pandas as pd
import plotly.express as px
import plotly.graph_objects as go

from ptl_core.filters import sample_table, select
from ptl_core.labels import sun_position

samples = sample_table(project)
lat, lon = float(samples["lat"].median()), float(samples["lon"].median())
offset = pd.Timedelta(minutes=float(samples["utc_offset"].median()))
year = pd.date_range(samples["time"].min().normalize(), periods=365 * 24, freq="h", tz="UTC")
sun = sun_position(year, np.full(len(year), lat), np.full(len(year), lon))
up = (sun["sun_altitude"] > 0).to_numpy()
sky = sun[up]

fig = px.scatter(samples, x="day_of_year", y="time_of_day", color="cloud_cover", symbol="is_primary",
                 hover_data=["image", "session", "time"], height=420,
                 labels={"day_of_year": "day of year (local)", "time_of_day": "time of day (local hours)"},
                 title=f"{len(samples)} samples over the year and the day")
local = (year + offset)[up]
band = pd.DataFrame({"doy": local.day_of_year, "hour": local.hour}).groupby("doy")["hour"].agg(["min", "max"])
fig.add_trace(go.Scatter(x=band.index, y=band["min"], line_color="orange", name="sunrise (hour)"))
fig.add_trace(go.Scatter(x=band.index, y=band["max"] + 1, line_color="orange", name="sunset (hour)"))
fig.show()

fig = px.scatter(samples, x="sun_azimuth", y="sun_altitude", color="day_of_year", height=420,
                 hover_data=["image", "session", "time"], title="Sun positions sampled (colour: day of year)")
fig.add_trace(go.Histogram2d(x=sky["sun_azimuth"], y=sky["sun_altitude"], nbinsx=72, nbinsy=30, opacity=0.35,
                             colorscale="Greys", showscale=False, name="possible (hourly over a year)"))
fig.update_layout(xaxis_title="sun azimuth (deg from north)", yaxis_title="sun altitude (deg)")
fig.show()
'''),
    code('''
# How uneven over the year: sessions per month (local time).
samples["month"] = (samples["time"] + offset).dt.month
coverage = samples.groupby("month")["session"].nunique().reindex(range(1, 13), fill_value=0)
fig = px.bar(x=coverage.index, y=coverage.to_numpy(), height=280, labels={"x": "month", "y": "sessions"},
             title="Sessions per month")
fig.show()
'''),
    md("""
## Exploring and labelling

The explorer and the label tool are linked: brush in the explorer and the label tool shows only the
selection. Tag with the buttons or the keys 1-9; every change is saved at once in
`PROJECT/user_labels.parquet` (atomic, locked, with undo).
"""),
    code('''
from ptl_widgets import LabelTool, SampleExplorer

explorer = SampleExplorer(project, color_by="sun_altitude")
tool = LabelTool(project, explorer=explorer, group="session", quick_tags=["snow", "construction", "people"])
display(explorer, tool)
'''),
    md("""
### Labels from Python

The same labels have a Python API (`ptl_core.user_labels`), for tags that come from somewhere else -- here
the demo's ground truth says which sessions have snow. Tagging twice changes nothing, and `undo` takes back
exactly what one edit changed.
"""),
    code('''
from ptl_core.user_labels import edit_user_labels, read_user_labels, undo_user_labels

truth = pd.read_parquet(PHOTOS_DIR / "truth.parquet")
snowy_images = set(truth.loc[truth["snow"], "image"])
snowy_ids = samples.loc[samples["image"].isin(snowy_images), "image_id"].to_numpy()
edit_user_labels(project, snowy_ids, add=["snow"])  # a second run finds them tagged and changes nothing
print(f"tagged {len(snowy_ids)} images 'snow'")

# An edit and its undo: a note on one image, then taken back.
note = edit_user_labels(project, snowy_ids[:1], note="fresh snow on the roofs")
print(read_user_labels(project).query("note != ''")[["image_id", "tags", "note"]])
undo_user_labels(project, note)
labels = read_user_labels(project)
print(f"after undo: {int((labels['note'] != '').sum())} notes, {len(labels)} labelled images")
tool.refresh()
'''),
    code('''
# Tags become boolean columns of the sample table, usable in every filter.
samples = sample_table(project)
print("tag columns:", [c for c in samples.columns if c.startswith("tag_")])
select(samples, "tag_snow")[["image", "session", "time", "tags"]].head()
'''),
    md("""
## A filtered time-lapse

One phenomenon only: `FILTER` (top of the notebook) keeps sunny afternoons. `ptl_core.timelapse.build_where`
writes such expressions from options (`sunny=True, hours=(12, 18)`, `exclude_tags=["snow"]`); the command
line takes the same expression: `ptl timelapse PROJECT out.mp4 --where "..."`.
"""),
    code('''
from IPython.display import Video

from ptl_core.timelapse import TimelapseOptions, build_where, make_timelapse, select_panoramas

print("build_where(sunny=True, hours=(12, 18), exclude_tags=['snow']) ->",
      build_where(sunny=True, hours=(12, 18), exclude_tags=["snow"]))
where = FILTER
chosen = select_panoramas(project, where)
if len(chosen) < 2:  # a small demo may have too few such sessions: fall back to daylight without snow
    where = build_where(sun_altitude=(0, 90), exclude_tags=["snow"])
    chosen = select_panoramas(project, where)
print(f"{where!r}: {len(chosen)} of {len(project.read('panoramas'))} sessions")

out = PROJECT_DIR / "timelapse_filtered.mp4"
report = make_timelapse(project, out, TimelapseOptions(fps=2, width=640, caption="%Y-%m-%d %H:%M"),
                        where=where, progress=False)
print(report.summary())
Video(str(out), embed=True, width=640, html_attributes="controls autoplay loop muted")
'''),
    code('''
from ptl_core.images import read_image

show_row([read_image(PROJECT_DIR / f) for f in chosen["file"][:4]],
         [f"{t:%Y-%m-%d %H:%M} UTC" for t in chosen["time"][:4]], width=240)
'''),
]

# -- 04 time splatting ----------------------------------------------------------------------------------------

SPLAT = [
    md("""
# Time splatting

A time-splatting model (paper Sec. 6) is two sets of 2D Gaussians on the panorama canvas, each also a
Gaussian over labels: **reflectance** Gaussians over the capture time `t`, **shading** Gaussians over
`t`, sun azimuth, sun altitude and cloud cover. The image is reflectance x shading x white balance x
exposure, so a fitted model separates the scene from its lighting, renders moments never captured and
relights one date with another's sun.

Here a small model is trained on the demo panoramas (CPU, a few minutes at most), compared with the
baselines on held-out sessions, split into intrinsic images, relit over a day and over the seasons, and
opened in the scrubber.
"""),
    *common(params='''\
LONG_SIDE = int(os.environ.get("PTL_SPLAT_LONG_SIDE", "128"))   # training resolution (longer side, px)
GAUSSIANS = int(os.environ.get("PTL_SPLAT_GAUSSIANS", "3000"))
ITERATIONS = int(os.environ.get("PTL_SPLAT_ITERATIONS", "200"))
HOLDOUT = 2       # held-out daytime sessions
RENDER_SIDE = 256  # longer side of the relighting frames (px)
# The relighting check against the street's exact renders: its own model, trained once and cached.
STREET_CAPTURES = int(os.environ.get("PTL_STREET_CAPTURES", "60"))
STREET_SIDE = int(os.environ.get("PTL_STREET_SIDE", "128"))
STREET_GAUSSIANS = int(os.environ.get("PTL_STREET_GAUSSIANS", "12000"))
STREET_ITERATIONS = int(os.environ.get("PTL_STREET_ITERATIONS", "2400"))'''),
    code('''
import pandas as pd
import torch

from ptl_core.splat.data import load_project

data = load_project(project, long_side=LONG_SIDE)
print(f"{len(data)} panoramas at {data.images.shape[2]}x{data.images.shape[1]}; skipped: {data.skipped or 'none'}")
# Hold out daytime sessions spread over the period (never the first or last, which fix the time range).
day = data.labels[(data.labels["sun_altitude"] > 5)].iloc[1:-1]
picks = np.linspace(0, len(day) - 1, HOLDOUT).round().astype(int) if len(day) else []
holdout = sorted({int(s) for s in day["session"].iloc[picks]})
train, held = data.split(holdout)
print(f"training on {len(train)} sessions, holding out sessions {holdout}")
data.labels[["session", "t", "sun_azimuth", "sun_altitude", "cloud_cover"]].round(3)
'''),
    code('''
import time

from ptl_core.splat.train import DensifyOptions, TrainingError, TrainOptions, fit

options = TrainOptions(gaussians=GAUSSIANS, iterations=ITERATIONS, long_side=LONG_SIDE,
                       densify=DensifyOptions(every=25), checkpoint_every=50)
checkpoint = project.splat_dir / f"notebook_{LONG_SIDE}px_{GAUSSIANS}g_{ITERATIONS}it.ckpt"
project.splat_dir.mkdir(exist_ok=True)
t0 = time.perf_counter()
try:
    model = fit(train, options, checkpoint=checkpoint, progress=False)  # resumes from the checkpoint when rerun
except TrainingError as exc:
    if "checkpoint was made with other" not in str(exc):
        raise
    # made by an older version of this notebook or of ptl_core: keep it aside and train afresh
    stale = checkpoint.rename(checkpoint.with_suffix(f".stale-{time.strftime('%Y%m%d-%H%M%S')}"))
    print(f"{exc}\\nmoved it to {stale.name}; training from scratch")
    model = fit(train, options, checkpoint=checkpoint, progress=False)
report = model.report
print(f"{report.steps} steps in {time.perf_counter() - t0:.0f} s ({report.steps_per_second:.1f} steps/s); "
      f"final loss {report.final_loss:.4f}; {report.n_reflectance} reflectance + {report.n_shading} shading "
      "Gaussians")
if report.losses:
    px_losses = pd.DataFrame(report.losses)
    import plotly.express as px

    fig = px.line(px_losses, x=px_losses.columns[0], y=px_losses.columns[1], height=280, log_y=True,
                  title="training loss")
    fig.show()
'''),
    md("""
## Held-out sessions against the baselines

Each held-out session is rendered at its own labels and predicted by the baselines from the training
sessions only: the nearest capture in time, a temporal low-pass (its width tuned by leave-one-out on the
training sessions), and the nearest capture in label space. PSNR and SSIM over covered pixels, sRGB.
`splat_residual` is the model's render corrected by what it gets wrong at the training sessions nearest in
the labels (regression kriging, `ptl_core.splat.residual`; beyond the paper): what no label explains, such
as one day's haze, comes back from the captures that share it.
"""),
    code('''
from ptl_core.images import linear_to_srgb
from ptl_core.splat.evaluate import heldout_predictions, heldout_scores
from ptl_core.splat.residual import ResidualCorrection

correction = ResidualCorrection.fit(model, train)  # the training sessions' residuals, once
scores = heldout_scores(model, train, held, residual=correction)
residual_k = scores.pop("residual_k", None)
width = scores.pop("lowpass_width", None) if isinstance(scores.get("lowpass_width"), float) else None
table = pd.DataFrame({k: v for k, v in scores.items() if isinstance(v, dict)}).T
print(f"low-pass width (normalised time): {width}")
display(table.round(3))
fig = px.bar(table.reset_index(names="method"), x="method", y="psnr", height=300,
             title="Held-out PSNR (dB, higher is better)")
fig.show()
'''),
    code('''
predictions = heldout_predictions(model, train, held, lowpass_width=width or 0.05, residual=correction)
for i in range(len(held)):
    names = ["truth", *predictions]
    pics = [held.images[i]] + [predictions[n][i] for n in predictions]
    show_row([linear_to_srgb(np.clip(p, 0, 1)) * held.masks[i][..., None] for p in pics],
             [f"session {held.sessions[i]}: {n}" for n in names], width=200)
'''),
    md("""
## Intrinsic images

The model's reflectance and shading for a few training sessions, next to Weiss (2001): the median of the
log-image derivatives over the sequence, integrated. The reflectance should keep the street's colours and
drop the shadows; the shading should hold the shadows and the light.
"""),
    code('''
from ptl_core.splat.baselines import weiss_intrinsic
from ptl_core.splat.evaluate import render_like

weiss_reflectance, weiss_shading = weiss_intrinsic(train.images, train.masks)
for i in np.linspace(0, len(train) - 1, min(3, len(train))).round().astype(int):
    out = render_like(model, train, i)
    show_row([linear_to_srgb(np.clip(train.images[i], 0, 1)), linear_to_srgb(np.clip(out["image"], 0, 1)),
              linear_to_srgb(np.clip(out["reflectance"], 0, 1)), np.clip(out["shading"][..., 0] / 2, 0, 1),
              linear_to_srgb(np.clip(weiss_reflectance, 0, 1)), np.clip(weiss_shading[i] / 2, 0, 1)],
             [f"session {train.sessions[i]}", "model", "reflectance", "shading / 2", "Weiss reflectance",
              "Weiss shading / 2"], width=170)
'''),
    md("""
Scored against exact truth: on a small synthetic scene whose reflectance and shading are known
(`moving_shadow_scene`, a block and a pole casting moving shadows), a model of the same kind is fitted and
both it and Weiss are scored by scale-invariant MSE, everywhere and inside cast shadows.
"""),
    code('''
from ptl_core.splat.data import moving_shadow_scene
from ptl_core.splat.evaluate import intrinsic_scores

scene_train, _scene, scene_truth = moving_shadow_scene(n_images=16)
scene_model = fit(scene_train, TrainOptions(gaussians=600, iterations=ITERATIONS, long_side=64,
                                            densify=DensifyOptions(every=50), checkpoint_every=10**9))
intrinsic = intrinsic_scores(scene_model, scene_train, scene_truth)
pd.DataFrame(intrinsic).T.round(5)
'''),
    md("""
## Relighting: one day and the seasons

The model renders any label vector, so the scene can be lit as on a day nobody captured. A **one-day
sweep** keeps the reflectance of one date and moves the sun from morning to evening (sun positions from
pvlib at the scene's location); a **seasonal sweep** renders local noon on the 1st of every month.
"""),
    code('''
from ptl_core.labels import sun_position
from ptl_core.splat.data import normalise_labels

cat = project.read("catalog")
lat, lon = float(cat["lat"].median()), float(cat["lon"].median())
offset = pd.Timedelta(minutes=float(cat["utc_offset"].median()))
t_start, t_end = cat["time"].min(), cat["time"].max()


def render_at(times_utc, cloud_cover=10.0, reflectance_time=None):
    """sRGB frames of the model at UTC times (sun by pvlib); reflectance from reflectance_time if given."""
    times_utc = pd.DatetimeIndex(times_utc)
    sun = sun_position(times_utc, np.full(len(times_utc), lat), np.full(len(times_utc), lon))
    frames = []
    for k, when in enumerate(times_utc):
        t = (when - t_start) / (t_end - t_start)
        t_refl = t if reflectance_time is None else (reflectance_time - t_start) / (t_end - t_start)
        raw = {"t": t, "sun_azimuth": sun["sun_azimuth"].iloc[k], "sun_altitude": sun["sun_altitude"].iloc[k],
               "cloud_cover": cloud_cover}
        lr = normalise_labels({**raw, "t": t_refl}, model.reflectance.spec.names)[0]
        ls = normalise_labels(raw, model.shading.spec.names)[0]
        with torch.no_grad():
            out = model.render(lr, ls, long_side=RENDER_SIDE)
        frames.append(linear_to_srgb(np.clip(out["image"].permute(1, 2, 0).numpy(), 0, 1)))
    return frames, sun


middle = t_start + (t_end - t_start) / 2
day = (middle + offset).normalize() - offset + pd.to_timedelta(np.arange(7, 20), unit="h")
frames, sun = render_at(day)
show_row(frames[::3], [f"{(d + offset):%H:%M}, sun {a:.0f} deg up"
                       for d, a in zip(day[::3], sun["sun_altitude"][::3], strict=True)], width=200)
show_animation(frames, fps=3, width=400)
'''),
    code('''
months = pd.date_range((t_start + offset).normalize(), (t_end + offset).normalize(), freq="MS")
noon = months + pd.Timedelta(hours=12) - offset
seasonal, sun = render_at(noon)
show_row(seasonal[::2], [f"{(d + offset):%b %Y} noon, sun {a:.0f} deg" for d, a in
                         zip(noon[::2], sun["sun_altitude"][::2], strict=True)], width=170)
show_animation(seasonal, fps=2, width=400)

# Relighting: every month's noon sun on the reflectance of the first date (the street before construction).
relit, _ = render_at(noon, reflectance_time=t_start)
show_row([seasonal[-1], relit[-1]], [f"{(noon[-1] + offset):%b %Y}", "same light, first date's reflectance"],
         width=240)
'''),
    md("""
## Relighting against the truth

The demo's photos come from a synthetic street whose image, reflectance and shading are known exactly at any
moment, so relighting can be checked, not only looked at. A model of the same kind is fitted to exact
captures of the street (downscaled, with exposure jitter and noise) at random moments of two summer weeks,
07:00 to 19:00 local time, under random clouds; it is then rendered hour by hour over one day of those
weeks, at moments it never saw, beside the scene's own render at the same sun position and cloud cover.
The model is trained once (a few minutes on 2 cores) and cached next to the demo project; a rerun loads it.
"""),
    code('''
import hashlib
import json

from ptl_core import metrics
from ptl_core.splat import load_model, save_model
from ptl_core.splat.data import resize_to, synthetic_scene_set
from ptl_core.synthetic import load_scene

street_scene = load_scene(PHOTOS_DIR)
scene_meta = json.loads((PHOTOS_DIR / "scene.json").read_text())
site, first_day = scene_meta["location"], pd.Timestamp(scene_meta["config"]["start"])
STREET = dict(n_images=STREET_CAPTURES, long_side=STREET_SIDE, days=(115.0, 129.0), hours=(7.0, 19.0))
street_options = TrainOptions(gaussians=STREET_GAUSSIANS, iterations=STREET_ITERATIONS, long_side=STREET_SIDE,
                              checkpoint_every=0)
street_set, _ = synthetic_scene_set(PHOTOS_DIR, **STREET)
key = hashlib.sha1(repr((sorted(STREET.items()), sorted(street_options.flat().items()),
                         (PHOTOS_DIR / "scene.json").read_bytes())).encode()).hexdigest()[:12]
cached = project.splat_dir / f"street_relight_{key}.pt"
if cached.is_file():
    street_model = load_model(cached)
    print(f"loaded the cached street model {cached.name}")
else:
    t0 = time.perf_counter()
    street_model = fit(street_set, street_options)
    save_model(street_model, cached)
    print(f"trained the street model in {time.perf_counter() - t0:.0f} s; cached as {cached.name}")
print(f"{len(street_set)} exact captures at {street_set.images.shape[2]}x{street_set.images.shape[1]}")
'''),
    code('''
# One day of those weeks, 07:00 to 19:00 local: the model at each hour's labels next to the scene's render.
sweep_day = (first_day + pd.Timedelta(days=122)).tz_localize(site["tz"])
sweep = (sweep_day + pd.to_timedelta(np.arange(7, 20), unit="h")).tz_convert("UTC")
sweep_sun = sun_position(sweep, np.full(len(sweep), site["lat"]), np.full(len(sweep), site["lon"]))
span = pd.Timedelta(days=float(scene_meta["config"]["span_days"]))
SWEEP_CLOUD = 10.0
renders, truths, rows = [], [], []
for k, when in enumerate(sweep):
    raw = {"t": (when - first_day.tz_localize(site["tz"]).tz_convert("UTC")) / span,
           "sun_azimuth": float(sweep_sun["sun_azimuth"].iloc[k]),
           "sun_altitude": float(sweep_sun["sun_altitude"].iloc[k]), "cloud_cover": SWEEP_CLOUD}
    with torch.no_grad():
        out = street_model.render(normalise_labels(raw, street_model.reflectance.spec.names)[0],
                                  normalise_labels(raw, street_model.shading.spec.names)[0], long_side=STREET_SIDE)
    pred = linear_to_srgb(np.clip(out["image"].permute(1, 2, 0).numpy(), 0, 1))
    exact = street_scene.render(when, raw["sun_azimuth"], raw["sun_altitude"], SWEEP_CLOUD)["image"]
    truth = linear_to_srgb(np.clip(resize_to(exact, STREET_SIDE), 0, 1))
    renders.append(pred)
    truths.append(truth)
    rows.append({"local time": f"{when.tz_convert(site['tz']):%H:%M}", "sun altitude": raw["sun_altitude"],
                 "sun azimuth": raw["sun_azimuth"], "PSNR (dB)": metrics.psnr(pred, truth),
                 "SSIM": metrics.ssim(pred, truth)})
sweep_scores = pd.DataFrame(rows)
print(f"relighting sweep: mean PSNR {sweep_scores['PSNR (dB)'].mean():.2f} dB, lowest "
      f"{sweep_scores['PSNR (dB)'].min():.2f} dB over {len(sweep_scores)} hours")
display(sweep_scores.round(2))
for k in range(0, len(sweep), 3):
    show_row([renders[k], truths[k]], [f"{rows[k]['local time']} model ({rows[k]['PSNR (dB)']:.1f} dB)",
                                       f"{rows[k]['local time']} truth"], width=240)
show_animation([np.concatenate([r, t], axis=1) for r, t in zip(renders, truths, strict=True)], fps=3, width=560)
'''),
    md("""
## The scrubber

Drag the date, time of day, sun and cloud sliders: the model renders in the browser (WebGL2), next to the
nearest real capture. `relight` takes the reflectance from a second date. *Corrected by the captures* (on)
multiplies the image by the residuals of the training sessions nearest the moment, as `splat_residual` above;
untick it to see the model alone. (A project's scrubber finds them in `splat/residuals.npz`, which
`ptl splat train` writes.)
"""),
    code('''
from ptl_widgets import SplatScrubber

scrubber = SplatScrubber(model, long_side=384, lat=lat, lon=lon, utc_offset_min=offset.total_seconds() / 60,
                         time_range=(t_start, t_end), residuals=correction)
scrubber
'''),
    code('''
# The scrubber's state from Python: the labels at its current moment and the frame it shows.
print({k: round(float(v), 3) for k, v in scrubber.raw_labels().items()})
show_row([scrubber.render_srgb()], ["image | reflectance | shading at the scrubber's moment"], width=720)
'''),
]

# -- 05 your own photos ---------------------------------------------------------------------------------------

OWN = [
    md("""
# Your own photos

The same steps on a folder of your photos: set `PHOTOS` (and, where the photos lack it, the time zone and
the place) in the next cell and run everything. Results go into `OWN_PROJECT`; every step is resumable, so
adding photos later and re-running only does the new work.

In CI this notebook runs on a real photo set when `../shared/data/openpano/apartment` is there (12 hand-held
photos of one panorama, EXIF times, no GPS), else on the demo's photos.
"""),
    code('''
# Parameters: point PHOTOS at your folder (PTL_PHOTOS works too).
import os
from pathlib import Path

os.environ.setdefault("GLOG_minloglevel", "2")  # COLMAP logs several lines per image

REPO = Path.cwd().parent
SHARED = Path(os.environ.get("PTL_SHARED_DATA", REPO.parent / "shared" / "data")) / "openpano" / "apartment"
DEMO_DIR = Path(os.environ.get("PTL_DEMO_DIR", REPO / "demo")).expanduser().resolve()
if os.environ.get("PTL_PROJECT"):
    DEMO_DIR = Path(os.environ["PTL_PROJECT"]).expanduser().resolve().parent
PHOTOS = Path(os.environ.get("PTL_PHOTOS") or (SHARED if SHARED.is_dir() else DEMO_DIR / "photos" / "images"))
OWN_PROJECT = Path(os.environ.get("PTL_OWN_PROJECT", DEMO_DIR / "own_project")).expanduser().resolve()

TZ = None              # e.g. "Europe/Zurich": for photos whose EXIF has no UTC offset
LAT, LON = None, None  # the place, for photos without GPS (sun position and weather need it)
SESSION_GAP_S = 60.0   # seconds between shots that start a new session
MAX_IMAGE_SIZE = 1024  # longest side for SIFT (smaller: faster, fewer matches)
WEATHER_FILE = None    # a meteostat-format hourly CSV; None asks meteostat (offline: no cloud cover)
print(f"photos:  {PHOTOS}\\nproject: {OWN_PROJECT}")
'''),
    md("""
## The options that matter

* **Ingest** (`IngestOptions`): `session_gap` splits the photos into sessions (a visit with a few shots);
  `tz` gives the time zone where the EXIF has only local time (most phones write the offset too); photos
  in a `primary/` sub-folder are each session's primary (else the first of the session).
* **Labels** (`LabelOptions`): `lat`/`lon` where the photos have no GPS; `weather` is where cloud cover comes
  from (meteostat when online, a local hourly file, or `offline=True` for none).
* **Registration** (`RegistrationOptions`): `features.max_image_size` and `features.max_features` trade
  speed for matches; `primary_by_centrality=True` picks each session's most central image as its primary
  (for folders without `primary/`); `strategy` is `graph` (the default), `all-to-one` or `sequential`.
* **Stitching** (`Stitcher`): `canvas=CanvasOptions(extent="sessions", margin=...)` sizes the canvas to what
  the sessions cover; `CanvasOptions(max_size=...)` caps it; a lens calibration (`ptl calibrate`) undistorts.
* **Time-lapse** (`TimelapseOptions`): `fps`, `width`, `smooth` (sessions, or a duration like `"7D"`),
  `spacing="even"` for frames evenly in time, `caption`.
* **Time splatting** (`SplatStep` or `ptl_core.splat.train.TrainOptions`): the number of Gaussians, the
  iterations and the resolution; notebook 04 shows it.
"""),
    code('''
from ptl_core.catalog import IngestOptions
from ptl_core.labels import LabelOptions, WeatherOptions
from ptl_core.pipeline import Pipeline
from ptl_core.registration import RegistrationOptions
from ptl_core.stitch import CanvasOptions, Stitcher
from ptl_core.timelapse import TimelapseOptions

registration = RegistrationOptions(primary_by_centrality=True)
registration.features.max_image_size = MAX_IMAGE_SIZE
pipeline = Pipeline(
    ingest=IngestOptions(session_gap=SESSION_GAP_S, tz=TZ),
    labels=LabelOptions(lat=LAT, lon=LON, weather=WeatherOptions(weather_file=WEATHER_FILE,
                                                                 offline=WEATHER_FILE is None)),
    registration=registration,
    stitcher=Stitcher(canvas=CanvasOptions(extent="sessions", margin=0.1, max_size=2048)),
    timelapse=TimelapseOptions(fps=4, width=960, smooth=1.0, caption="%Y-%m-%d %H:%M"),
    splat=None,  # see notebook 04 for time splatting
)
pipeline
'''),
    code('''
import time

t0 = time.perf_counter()
report = pipeline.run(PHOTOS, OWN_PROJECT, progress=False, echo=None)
print(report.summary())
print(f"pipeline: {time.perf_counter() - t0:.0f} s")
'''),
    md("""
## What came out

The report above says what was read and what was skipped, and why: photos without a UTC offset (pass `TZ`),
photos without a position (pass `LAT`, `LON`), images the stitcher left out. The panorama canvas is the
reference photo's plane, which holds a rotation of up to about 120 degrees around it; images of a wider
sweep (like the 360-degree `openpano/apartment` set) would land at infinity on it, so they are named and
skipped, and the rest is stitched. A time-lapse of one place from one standpoint stays well inside that.
"""),
    code('''
import base64

from IPython.display import HTML, Video, display

from ptl_core.filters import sample_table
from ptl_core.images import read_image
from ptl_core.project import Project

own = Project(OWN_PROJECT)
samples = sample_table(own)
print(f"{len(samples)} images in {samples['session'].nunique()} sessions; time from: "
      f"{samples['time_source'].value_counts().to_dict()}; registered: {int(samples['registered'].sum())}")
samples[["image", "session", "is_primary", "time", "sun_altitude", "cloud_cover", "registered"]].head(10)
'''),
    code('''
import io

from PIL import Image

panoramas = own.read("panoramas").sort_values("time") if own.has("panoramas") else None
if panoramas is not None and len(panoramas):
    tags = []
    for file, when in zip(panoramas["file"][:3], panoramas["time"][:3], strict=True):
        buf = io.BytesIO()
        Image.fromarray(read_image(OWN_PROJECT / file)).save(buf, "JPEG", quality=85)
        tags.append(f'<figure style="display:inline-block;margin:2px"><img style="width:420px" '
                    f'src="data:image/jpeg;base64,{base64.b64encode(buf.getvalue()).decode()}">'
                    f'<figcaption style="font-size:11px">{when:%Y-%m-%d %H:%M} UTC</figcaption></figure>')
    display(HTML("".join(tags)))
video = OWN_PROJECT / "timelapse.mp4"
if video.is_file():
    display(Video(str(video), embed=True, width=640, html_attributes="controls autoplay loop muted"))
'''),
    code('''
# Explore and label your own project exactly as in notebooks 01 and 03.
from ptl_widgets import AlignmentGraphView, SampleExplorer

display(SampleExplorer(own), AlignmentGraphView(own))
'''),
]

NOTEBOOKS = {
    "01_quickstart.ipynb": QUICKSTART,
    "02_registration.ipynb": REGISTRATION,
    "03_explore_label_filter.ipynb": EXPLORE,
    "04_time_splatting.ipynb": SPLAT,
    "05_your_own_photos.ipynb": OWN,
}


def build(cells: list, stem: str) -> nbformat.NotebookNode:
    nb = new_notebook(cells=cells)
    for i, cell in enumerate(nb.cells):
        cell.id = f"{stem[:2]}-{i:02d}"  # deterministic ids: regenerating changes nothing
    nb.metadata = {
        "kernelspec": {"display_name": "Python 3 (ipykernel)", "language": "python", "name": "python3"},
        "language_info": {"name": "python", "version": "3.11"},
    }
    return nb


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=HERE, help="folder to write into (default: notebooks/)")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for name, cells in NOTEBOOKS.items():
        nb = build(cells, name)
        nbformat.validate(nb)
        text = nbformat.writes(nb) + "\n"
        path = args.out / name
        if not path.exists() or path.read_text() != text:
            tmp = path.with_suffix(".ipynb.tmp")
            tmp.write_text(text)
            tmp.replace(path)
            print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
