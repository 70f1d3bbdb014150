"""Scale benchmark: the whole pipeline at N photos, each stage in its own process, time and peak memory per stage,
growth exponents over N, an incremental re-run, 1 vs 2 dask workers and a projection to 100k photos.

    PYTHONPATH=. nice -n 10 python3 benchmarks/scale.py --sizes 250,1000 [--workers-at 250] [--no-incremental]
    PYTHONPATH=. python3 benchmarks/scale.py --pairs-only      # the pair-count pass alone, seconds
    PYTHONPATH=. nice -n 10 python3 benchmarks/scale.py --keep-sweep 250   # after a run at 250: keep_within_px
    PYTHONPATH=. nice -n 10 python3 benchmarks/scale.py --pair-sweep 2500   # fewer pairs against accuracy
    PYTHONPATH=. nice -n 10 python3 benchmarks/scale.py --feature-sweep 1000   # SIFT on fewer pixels
    PYTHONPATH=. python3 benchmarks/scale.py --incremental-again 10000 --days 9   # one more session, timed
    PYTHONPATH=. python3 benchmarks/scale.py --widgets-only --sizes 250,1000,2500   # after runs at those sizes
    PYTHONPATH=. nice -n 5 python3 benchmarks/scale.py --sizes 10000 --resume --synth-workers 2   # hours:
        # stop it with SIGTERM (kill PID) and run the same line again later; it goes on where it stopped

For each N the synthetic generator (preset ``scale``: the demo street at the paper's working size, 1024x768)
writes about N photos (N / 3.5 sessions: a primary and 1-4 secondaries each). The last session is held back;
the stages run as separate processes (``ptl`` commands, or a few lines of ``ptl_core`` for the parts of
registration), each timed by wall clock, with the peak resident memory of its whole process tree (sampled
every 0.1 s with psutil, dask workers included):

ingest, labels (offline, the generator's weather file), features (SIFT into colmap.db), pairs (selection
alone) and matching, graph and refinement (one registration whose own timings split them), stitching,
time-lapse, splat (data loading plus a fixed number of training steps, when torch is installed).

Also per N: disk used (photos, project), pairs per photo, accuracy against the synthetic truth (sessions whose
every photo is within 2 px), and the incremental run: the held-back session's photos copied into the photo
folder and ``ptl run`` again, timed, with a check that only its photos were extracted and only pairs with one of
them matched. With ``--workers-at N``: extraction plus matching of that project again from an empty database in
one process, on 1 dask worker and on 2 (speed-up, overhead per task, bytes through the driver), and from those
per-task costs a labelled projection for a 100k-photo project on a 16-node cluster.

With ``--widgets`` (after the sizes) or ``--widgets-only`` (on the finished projects under ``--work``): in a real
JupyterLab and headless Chromium (needs /usr/bin/chromium, playwright and the built JS), each size's first render
of the explorer (and its brush-to-kernel latency), the label tool (and until its thumbnails in view are shown),
the alignment-graph view and the App, with the cached layout and thumbnails removed first (``widgets`` per size,
``widget_growth_exponents``).

First, with no photos at all, a pass over synthetic catalogs of 250 to 100,000 photos times
``pairs_for_sessions`` alone and records pairs per photo (``pair_scaling``), with the matching time those pairs
would take at the largest measured run's seconds per pair: where the windows fill and pairs/photo saturates.

Results merge into benchmarks/results/scale.json by N, so sizes can be run at different times; the growth
exponent of each stage (least squares of log time on log N over every N in the file) is printed and written.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
from _common import REPO, RESULTS_DIR, machine_info, read_results, write_results

OUT = RESULTS_DIR / "scale.json"
PHOTOS_PER_SESSION = 3.5  # the demo's primary plus 1..4 secondaries
SPLAT_STEPS = 20
STAGES = ("ingest", "labels", "features", "pairs", "matching", "graph", "refinement", "stitching", "timelapse",
          "splat")
ALIVE_EVERY_S = 10.0  # how often a resumable run records how long its running stage has run


class RunState:
    """What a ``--resume`` run at one N has measured so far, in ``root/run_state.json``, so that a run longer
    than one sitting (10k photos: hours) goes on where it stopped.

    A finished stage is not run again. A stage stopped part-way (SIGTERM, Ctrl-C, or the machine gone: its
    running time is recorded every ``ALIVE_EVERY_S``) runs again on what it left in the project: extraction skips
    the photos already in ``colmap.db``, matching the pairs already tried, stitching the panoramas up to date.
    Its seconds are the sum over its segments (work a segment lost when stopped is done again and counted
    twice, so the sum is an upper bound); its peak memory the largest.
    """

    def __init__(self, root: Path):
        self.path = root / "run_state.json"
        self.data = json.loads(self.path.read_text()) if self.path.exists() else {}
        self.data.setdefault("done", {})
        self.data.setdefault("segments", {})
        self.data.setdefault("sittings", []).append(time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
        running = self.data.pop("running", None)
        if running:  # the last sitting stopped inside this stage: what it ran is a segment
            self.data["segments"].setdefault(running["stage"], []).append(
                {"seconds": round(running["seconds"], 3), "peak_rss_mb": round(running["peak_rss_mb"], 1),
                 "stopped": True})
            self.save()

    def save(self) -> None:
        from ptl_core.project import atomic_write_text

        atomic_write_text(self.path, json.dumps(self.data, indent=1, default=str))

    def done(self, name: str) -> dict | None:
        return self.data["done"].get(name)

    def record(self, name: str, value: dict) -> dict:
        self.data["done"][name] = value
        self.save()
        return value

    def measure(self, name: str, cmd: list[str]) -> dict:
        """``run_measured(cmd)`` unless ``name`` is done; the segments of earlier sittings summed in."""
        if name in self.data["done"]:
            print(f"  {name}: done in an earlier sitting ({self.data['done'][name]['seconds']:.0f} s)", flush=True)
            return self.data["done"][name]
        earlier = self.data["segments"].get(name, [])

        def alive(seconds: float, peak_mb: float) -> None:
            self.data["running"] = {"stage": name, "seconds": seconds, "peak_rss_mb": peak_mb,
                                    "at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
            self.save()

        r = run_measured(cmd, alive=alive)
        r["load_average"] = round(os.getloadavg()[0], 2)  # the machine's load as the stage ended
        self.data.pop("running", None)
        if earlier:
            r = {**r, "seconds": round(sum(s["seconds"] for s in earlier) + r["seconds"], 3),
                 "peak_rss_mb": max([r["peak_rss_mb"]] + [s["peak_rss_mb"] for s in earlier]),
                 "segments": [*earlier, {"seconds": r["seconds"], "peak_rss_mb": r["peak_rss_mb"],
                                         **({"report": r["report"]} if "report" in r else {})}]}
        return self.record(name, r)


def run_progress(root: Path) -> dict:
    """A stopped ``--resume`` run's state, for the results file: each finished stage's seconds and peak, the
    segments of the unfinished ones (the stage it stopped in last), and its sittings."""
    data = json.loads((root / "run_state.json").read_text())
    segments = {k: list(v) for k, v in data.get("segments", {}).items()}
    if data.get("running"):
        r = data["running"]
        segments.setdefault(r["stage"], []).append({"seconds": round(r["seconds"], 1),
                                                    "peak_rss_mb": round(r["peak_rss_mb"], 1), "stopped": True,
                                                    "at": r["at"]})
    return {"done": {k: {"seconds": v.get("seconds"), "peak_rss_mb": v.get("peak_rss_mb"),
                         **({"report": v["report"]} if k == "features" and "report" in v else {})}
                     for k, v in data["done"].items()},
            "unfinished_segments": segments, "sittings": data.get("sittings", [])}


class NoState:
    """``RunState``'s calls for a run that starts afresh and keeps nothing."""

    def done(self, name: str) -> None:
        return None

    def record(self, name: str, value: dict) -> dict:
        return value

    def measure(self, name: str, cmd: list[str]) -> dict:
        return run_measured(cmd)


def run_measured(cmd: list[str], cwd: Path | None = None, alive=None) -> dict:
    """Run ``cmd``; wall seconds, peak RSS of its process tree (MB), return code and its stdout's last lines.

    ``alive(seconds, peak_rss_mb)`` is called every few seconds while it runs, and once more if this run is
    stopped (a signal raising in the main thread: the command is terminated, then the exception goes on).
    """
    import psutil

    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=cwd)
    peak = [0]
    stop = threading.Event()

    def sample():
        try:
            root = psutil.Process(proc.pid)
        except psutil.NoSuchProcess:
            return
        while not stop.is_set():
            try:
                rss = root.memory_info().rss
                for c in root.children(recursive=True):
                    try:
                        rss += c.memory_info().rss
                    except psutil.NoSuchProcess:
                        pass
                peak[0] = max(peak[0], rss)
            except psutil.NoSuchProcess:
                return
            if alive is not None and time.perf_counter() - last[0] >= ALIVE_EVERY_S:
                last[0] = time.perf_counter()
                alive(last[0] - t0, peak[0] / 2**20)
            stop.wait(0.1)

    last = [t0]
    th = threading.Thread(target=sample, daemon=True)
    th.start()
    try:
        out = proc.communicate()[0]
    except BaseException:
        proc.terminate()
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        stop.set()
        th.join()
        if alive is not None:
            alive(time.perf_counter() - t0, peak[0] / 2**20)
        raise
    stop.set()
    th.join()
    seconds = time.perf_counter() - t0
    lines = [ln for ln in out.splitlines() if ln.strip() and (ln[:1] not in "IW" or ln.startswith("{"))]
    if proc.returncode != 0:
        print(out[-3000:])
        raise RuntimeError(f"{' '.join(map(str, cmd[:4]))} ... failed ({proc.returncode})")
    result = {"seconds": round(seconds, 3), "peak_rss_mb": round(peak[0] / 2**20, 1)}
    for ln in reversed(lines):  # a stage script prints one JSON line last
        if ln.startswith("{"):
            result["report"] = json.loads(ln)
            break
    result["tail"] = lines[-3:]
    return result


def ptl(*args) -> list[str]:
    return [sys.executable, "-m", "ptl_core.cli", *map(str, args)]


def py(code: str, *args) -> list[str]:
    return [sys.executable, "-c", code, *map(str, args)]


# the parts of registration, each in its own process (a few lines of ptl_core)
FEATURES = """
import json, sys
from ptl_core.project import Project
from ptl_core.registration import FeatureOptions
from ptl_core.registration.features import extract_features
p = Project(sys.argv[1])
rep = extract_features(p, p.read("catalog"), FeatureOptions(extractor=sys.argv[2]))
print(json.dumps({"extracted": len(rep.extracted), "skipped": len(rep.skipped), "seconds": rep.seconds}))
"""
REGISTER = """
import json, sys, time
from ptl_core.project import Project
from ptl_core.registration import PairOptions, RegistrationOptions, register
from ptl_core.registration.pairs import pairs_for_sessions
p = Project(sys.argv[1])
opt = RegistrationOptions()
if len(sys.argv) > 4:  # session_window,secondary_window,global_primaries
    sw, sec, gp = (int(v) for v in sys.argv[4].split(","))
    opt.pairs = PairOptions(session_window=sw, secondary_window=sec, global_primaries=gp)
opt.refine.enabled = sys.argv[2] == "refine"
if len(sys.argv) > 3 and sys.argv[3] != "0":
    from ptl_core.distributed import Distributed
    opt.distributed = Distributed(workers=int(sys.argv[3]))
cat = p.read("catalog")
t = time.perf_counter()
po = opt.pairs
pairs = pairs_for_sessions(cat, po.session_window, po.secondary_window, po.global_primaries)
pairs_s = time.perf_counter() - t
r = register(p, opt)
print(json.dumps({"timings": r.timings, "counts": r.counts, "pairs_s": pairs_s, "pairs": len(pairs),
                  "refinement": None if r.refinement is None else {
                      "model": r.refinement.model, "n_points": r.refinement.n_points,
                      "after_median": r.refinement.after_median}}, default=float))
"""


def du_mb(path: Path) -> float:
    total = 0
    for root, _, files in os.walk(path):
        for f in files:
            fp = Path(root) / f
            if not fp.is_symlink():
                total += fp.stat().st_size
    return round(total / 2**20, 1)


def accuracy(project: Path, photos: Path) -> dict:
    from ptl_core.project import Project
    from ptl_core.synthetic import load_truth
    from ptl_core.synthetic.truth import registration_errors, session_errors

    p = Project(project)
    err = registration_errors(p.read("registration"), load_truth(photos), p.read("catalog"))
    s = session_errors(err)
    return {"sessions": len(s), "sessions_within_2px": int(s["within"].sum()),
            "fraction_within_2px": float(s["within"].mean()),
            "registered": int(err["registered"].sum()), "images": len(err),
            "median_error_px": float(np.nanmedian(err["error"])), "p95_error_px": float(np.nanpercentile(
                err["error"].dropna(), 95)) if err["error"].notna().any() else None}


def segment_seconds(measured: dict, part) -> float:
    """The seconds of a registration part (``part(report)``) summed over a resumed stage's segments; a segment
    stopped part-way counts its whole wall time (it printed no report)."""
    segments = measured.get("segments") or [measured]
    return float(sum(part(s["report"]) if "report" in s else s["seconds"] for s in segments))


class RunConfig:
    """The extractor and pair windows of the main run's features and registration (``--extractor``,
    ``--pairs``); anything but the defaults is recorded apart from the default rows, under ``configurations``."""

    def __init__(self, extractor: str = "colmap", pairs: tuple[int, int, int] | None = None):
        self.extractor, self.pairs = extractor, pairs

    @property
    def default(self) -> bool:
        return self.extractor == "colmap" and self.pairs is None

    @property
    def pairs_arg(self) -> str | None:
        """The pair windows as ``--pairs`` and the stage script take them (``SW,SEC,GP``)."""
        return None if self.pairs is None else ",".join(map(str, self.pairs))

    @property
    def label(self) -> str:
        return f"{self.extractor} SIFT, " + ("default pairs" if self.pairs is None else f"pairs {self.pairs_arg}")

    def register_args(self) -> list[str]:
        return [] if self.pairs is None else [self.pairs_arg]

    def run_flags(self) -> list[str]:
        """``ptl run``'s flags for the same settings (the database keeps its extractor anyway)."""
        flags = ["--extractor", self.extractor]
        if self.pairs is not None:
            sw, sec, gp = self.pairs
            flags += ["--session-window", sw, "--secondary-window", sec, "--global-primaries", gp]
        return [str(f) for f in flags]


def late_stage_commands(project: Path) -> dict[str, list[str]]:
    """The commands of the stitching, time-lapse and splat stages (``one_size``, ``--remeasure``)."""
    return {"stitching": ptl("stitch", project, "--quiet"),
            # the options of `ptl run`'s time-lapse (a caption), so that an incremental `ptl run` finds its parts
            "timelapse": ptl("timelapse", project, "--out", project / "timelapse.mp4", "--caption", "%Y-%m-%d %H:%M"),
            # one training, as every size was measured: the default's relight-weight choice trains a second model
            # on 2/3 of the sessions (README, "How far to trust the model's light")
            "splat": ptl("splat", "train", project, "--iterations", SPLAT_STEPS, "--size", 128, "--gaussians", 2000,
                         "--relight-validation-every", 0)}


def one_size(n: int, work: Path, incremental: bool, splat: bool, reuse_photos: bool = False,
             synth_workers: int = 1, resume: bool = False, config: RunConfig | None = None) -> dict:
    from ptl_core.synthetic import load_truth

    config = config or RunConfig()
    root = work / f"n{n}"
    photos, project, held = root / "photos", root / "project", root / "held_back"
    sessions = max(2, round(n / PHOTOS_PER_SESSION))
    res: dict = {"n_sessions": sessions}
    if not config.default:
        res["configuration"] = {"extractor": config.extractor, "pairs": config.pairs, "label": config.label}
    print(f"\n=== N ~ {n}: {sessions} sessions")
    state = RunState(root) if resume else NoState()
    if project.exists() and not (resume and state.done("ingest")):
        shutil.rmtree(project)
    earlier = results_rows(read_results(OUT), config).get(str(n), {}).get("synth")
    if state.done("synth"):
        res["synth"] = state.done("synth")
    elif reuse_photos and earlier and (photos / "truth.parquet").exists():
        # the photos of an earlier run at this N (the generator is deterministic); its synth measurement stays
        res["synth"] = {**earlier, "reused_by_a_later_run": True}
    else:
        # the generator is not resumable (an unfinished data set is written again), so it is measured whole
        res["synth"] = run_measured(ptl("synth", photos, "--preset", "scale", "--sessions", sessions, "--quiet",
                                        "--workers", synth_workers))
        res["synth"]["workers"] = synth_workers
        state.record("synth", res["synth"])
    truth = load_truth(photos)
    last = int(truth["session"].max())
    new = truth.loc[truth["session"] == last, "image"].tolist()
    held.mkdir(parents=True, exist_ok=True)
    for name in new:  # held back for the incremental run
        if (photos / "images" / name).exists() and not state.done("incremental_started"):
            shutil.move(photos / "images" / name, held / name)
    res["photos"] = len(truth) - len(new)
    res["held_back"] = len(new)
    print(f"{res['photos']} photos (+{len(new)} held back), synth {res['synth']['seconds']:.0f} s", flush=True)
    weather = photos / "weather_hourly.csv.gz"
    stages: dict = {}
    stages["ingest"] = dict(state.measure("ingest", ptl("ingest", photos / "images", project, "--quiet")))
    stages["labels"] = dict(state.measure("labels", ptl("labels", project, "--weather-file", weather, "--offline")))
    stages["features"] = dict(state.measure("features", py(FEATURES, project, config.extractor)))
    m = state.measure("register_norefine", py(REGISTER, project, "norefine", 0, *config.register_args()))
    rep = m["report"]
    stages["pairs"] = {"seconds": rep["pairs_s"], "peak_rss_mb": m["peak_rss_mb"], "in": "matching process"}
    stages["matching"] = {"seconds": segment_seconds(m, lambda r: r["timings"]["match"]),
                          "peak_rss_mb": m["peak_rss_mb"], "process_seconds": m["seconds"],
                          **({"segments": len(m["segments"])} if "segments" in m else {})}
    g = state.measure("register_refine", py(REGISTER, project, "refine", 0, *config.register_args()))
    rep2 = g["report"]
    stages["graph"] = {"seconds": rep2["timings"]["graph"], "peak_rss_mb": g["peak_rss_mb"]}
    stages["refinement"] = {"seconds": segment_seconds(g, lambda r: r["timings"]["solve"]),
                            "peak_rss_mb": g["peak_rss_mb"], "process_seconds": g["seconds"],
                            **(rep2["refinement"] or {})}
    late = late_stage_commands(project)
    stages["stitching"] = dict(state.measure("stitching", late["stitching"]))
    stages["timelapse"] = dict(state.measure("timelapse", late["timelapse"]))
    if splat:
        stages["splat"] = dict(state.measure("splat", late["splat"]))
        stages["splat"]["steps"] = SPLAT_STEPS
    for k, v in stages.items():
        v.pop("tail", None)
        v.pop("report", None)
        print(f"  {k:<11} {v['seconds']:9.2f} s  peak {v['peak_rss_mb']:8.1f} MB")
    res["stages"] = stages
    res["register_counts"] = rep2["counts"]
    res["pairs_selected"] = int(rep["counts"]["pairs_selected"])
    res["pairs_per_photo"] = res["pairs_selected"] / res["photos"]
    res["accuracy"] = accuracy(project, photos)
    res["peak_rss_mb"] = max(v["peak_rss_mb"] for v in stages.values())
    res["pipeline_seconds"] = sum(v["seconds"] for v in stages.values())
    res["disk_mb"] = {"photos": du_mb(photos), "project": du_mb(project),
                      "colmap_db": round((project / "colmap.db").stat().st_size / 2**20, 1)}
    a = res["accuracy"]
    print(f"  accuracy: {a['sessions_within_2px']}/{a['sessions']} sessions within 2 px; pairs/photo "
          f"{res['pairs_per_photo']:.2f}; peak {res['peak_rss_mb']:.0f} MB; disk {res['disk_mb']}")

    if incremental:
        before_file = root / "incremental_before.json"

        def add() -> list[str]:
            for name in new:
                shutil.copy2(held / name, photos / "images" / name)
            return new

        res["incremental"] = measure_incremental(project, photos, new, add, state, before_file if resume else None,
                                                 config.run_flags())
    if resume:
        res["sittings"] = state.data["sittings"]  # when each sitting of this run started
    return res


WIDGET_ROOTS = {
    "explorer": ".ptl-explorer[data-rendered='1']",
    "labeltool": ".ptl-labeltool[data-rendered='1']",
    "graph": ".ptl-graph canvas[data-frames]",
    "app": ".ptl-app[data-rendered='1'] .ptl-graph canvas[data-frames]",
}
EXPLORER_PANEL = ".ptl-explorer .ptl-scatter[data-x='day_of_year'][data-y='time_of_day']"
APP_PANEL = ".ptl-app .ptl-scatter[data-x='day_of_year'][data-y='time_of_day']"
# after a brush in the App's explorer: the page-clock ms until the grid, the graph and the scrubber's step list
# show the explorer's new selection count, and until the graph's next WebGL frame; and that count
APP_WAIT = """([prev]) => new Promise((resolve) => {
  const q = (s) => document.querySelector(s);
  let views = null, count = null;
  const check = () => {
    const now = performance.now() - window.__ptlBrushT0;
    const e = q('.ptl-app .ptl-explorer')?.dataset.selected;
    if (views === null && e && e !== prev && q('.ptl-app .ptl-labeltool')?.dataset.selected === e
        && q('.ptl-app .ptl-graph')?.dataset.highlighted === e && q('.ptl-app .ptl-scrub')?.dataset.selected === e) {
      views = now; count = e;
    }
    const frames = Number(q('.ptl-app .ptl-graph canvas').dataset.frames || 0);
    if (views !== null && frames > window.__ptlFrames0) return resolve([views, now, count]);
    if (now > 120000) return resolve([views, null, count ?? e]);
    requestAnimationFrame(check);
  };
  check();
})"""
# started before the cell runs: the page-clock ms until every tile the grid has put in the page shows its
# thumbnail (or says it has none), in window.__ptlThumbs = [ms, tiles]
WATCH_THUMBS = """([sel, timeout]) => {
  const t0 = performance.now();
  window.__ptlThumbs = null;
  const check = () => {
    const root = document.querySelector(sel);
    const tiles = root ? root.querySelectorAll('.ptl-tile').length : 0;
    const done = root ? root.querySelectorAll("img[data-loaded='1'], [data-missing='1']").length : 0;
    if (tiles > 0 && done >= tiles) { window.__ptlThumbs = [performance.now() - t0, tiles]; return; }
    if (performance.now() - t0 > timeout) { window.__ptlThumbs = [null, tiles]; return; }
    requestAnimationFrame(check);
  };
  check();
}"""



def measure_incremental(project: Path, photos: Path, new: list[str], add, state, before_file: Path | None,
                        run_flags: list[str] = ()) -> dict:
    """``add()`` puts the photos ``new`` into the photo folder (and returns their names: ``new`` may be empty
    until they are made); then ``ptl run`` again, timed, and what it did:
    photos extracted, pairs matched (and whether each has a new photo), panoramas written again, accuracy.

    ``before_file`` (a resumable run): what was there before is recorded in it before the photos go in, and a
    later sitting that finds ``incremental_started`` done reads it back instead.
    """
    from ptl_core.project import Project, atomic_write_text
    from ptl_core.registration.database import database_images, tried_pairs

    db = project / "colmap.db"
    if state.done("incremental_started") and before_file is not None:  # the photos are in already: as recorded
        b = json.loads(before_file.read_text())
        before_names, before_pairs = set(b["names"]), {tuple(q) for q in b["pairs"]}
        panos = {project / "panoramas" / f: t for f, t in b["panoramas"].items()}
    else:
        before_names, before_pairs = set(database_images(db)), tried_pairs(db)
        panos = {f: f.stat().st_mtime_ns for f in (project / "panoramas").glob("session_*")}
        if before_file is not None:
            atomic_write_text(before_file, json.dumps({"names": sorted(before_names),
                                                       "pairs": sorted(before_pairs),
                                                       "panoramas": {f.name: t for f, t in panos.items()}}))
            state.record("incremental_started", {"seconds": 0.0})
        new = add()
    inc = dict(state.measure("incremental", ptl("run", photos / "images", project, "--no-splat", "--quiet",
                                                "--weather-file", photos / "weather_hourly.csv.gz",
                                                *run_flags)))
    ids = database_images(db)  # name -> COLMAP image_id
    after_names, after_pairs = set(ids), tried_pairs(db)
    cat = Project(project).read("catalog")
    new_ids = set(cat.loc[cat["image"].isin(new), "image_id"].astype(int))
    added = after_names - before_names
    new_cids = {ids[nm] for nm in added}
    fresh = after_pairs - before_pairs
    only_new = all(i in new_cids or j in new_cids for i, j in fresh)
    inc.pop("report", None)
    # panoramas written again (their files' mtimes changed) and the re-run line of the register summary
    rewritten = sorted(f.name for f, t in panos.items() if not f.exists() or f.stat().st_mtime_ns != t)
    pano_table = Project(project).read("panoramas")
    rerun = [ln for ln in (project / "graph" / "summary.txt").read_text().splitlines()
             if ln.startswith(("re-run:", "pairs:", "time:"))]
    out = {**inc, "new_photos": len(new), "extracted": len(added),
           "extracted_only_new": {n.split(".")[0] for n in added} == {str(i) for i in new_ids},
           "pairs_matched": len(fresh), "matched_only_pairs_with_new": bool(only_new),
           "sessions_before": len(panos) // 2, "panorama_files_rewritten": rewritten,
           "sessions_restitched": len({f.split("_")[1].split(".")[0] for f in rewritten}),
           "sessions_in_table": len(pano_table), "register_summary": rerun, "accuracy": accuracy(project, photos)}
    print(f"  incremental (+{len(new)} photos, ptl run): {inc['seconds']:.1f} s, peak {inc['peak_rss_mb']:.0f} MB, "
          f"extracted {len(added)}, matched {len(fresh)} pairs, only new: {out['extracted_only_new']} / {only_new}; "
          f"re-stitched {out['sessions_restitched']} of {len(pano_table)} sessions; "
          f"{out['accuracy']['sessions_within_2px']}/{out['accuracy']['sessions']} sessions within 2 px; "
          + "; ".join(rerun), flush=True)
    return out


def add_session_again(root: Path, days: int) -> list[str]:
    """A further session for ``--incremental-again``: the held-back photos again, their EXIF time and name
    ``days`` later (JPEG re-encoded at quality 92), and their truth rows as a new last session."""
    import pandas as pd
    from PIL import ExifTags, Image

    held, images = root / "held_back", root / "photos" / "images"
    truth_path = root / "photos" / "truth.parquet"
    truth = pd.read_parquet(truth_path)
    rows, names = [], []
    for name in sorted(p.name for p in held.iterdir()):
        first = truth.loc[truth["image"] == name].iloc[0]
        when = first["time"] + pd.Timedelta(days=days)  # UTC; EXIF holds local time, shifted the same
        im = Image.open(held / name)
        exif = im.getexif()
        sub = exif.get_ifd(ExifTags.IFD.Exif)
        local = pd.to_datetime(sub[ExifTags.Base.DateTimeOriginal], format="%Y:%m:%d %H:%M:%S") + pd.Timedelta(
            days=days)
        sub[ExifTags.Base.DateTimeOriginal] = local.strftime("%Y:%m:%d %H:%M:%S")
        out = f"IMG_{local.strftime('%Y%m%d_%H%M%S')}.jpg"
        if (images / out).exists():
            raise SystemExit(f"{images / out}: exists already; choose other --days")
        im.save(images / out, "JPEG", quality=92, exif=exif, subsampling=2)
        rows.append({**first.to_dict(), "image": out, "session": int(truth["session"].max()) + 1, "time": when})
        names.append(out)
    pd.concat([truth, pd.DataFrame(rows)], ignore_index=True).to_parquet(truth_path)
    return names


def incremental_again(n: int, work: Path, days: int, config: RunConfig | None = None) -> dict:
    """One more session added to the finished size-``n`` project under ``work`` and ``ptl run`` again (with
    ``config``'s flags, as the project's run)."""
    root = work / f"n{n}"
    res = measure_incremental(root / "project", root / "photos", [], lambda: add_session_again(root, days),
                              NoState(), None, (config or RunConfig()).run_flags())
    res["added"] = f"the held-back photos again, {days} days later (a new last session)"
    return res

REMEASURABLE = ("stitching", "timelapse", "splat")


def remeasure_stages(n: int, work: Path, names: list[str]) -> dict:
    """The finished size-``n`` project's ``names`` stages (of ``REMEASURABLE``) run again, timed, with their
    work redone as in the first run (every panorama stitched again, the video's parts encoded again, the
    splat trained afresh), with the same commands as ``one_size``; their records, to replace the row's."""
    project = work / f"n{n}" / "project"
    if not (project / "panoramas.parquet").exists():
        raise SystemExit(f"{project}: no finished size-{n} run to measure stages of again")
    cmds = late_stage_commands(project)
    cmds["stitching"] = [*cmds["stitching"], "--force"]
    out = {}
    for name in REMEASURABLE:  # in pipeline order, whatever order they were asked in
        if name not in names:
            continue
        if name == "timelapse":  # no parts kept from before: every frame read and encoded again
            shutil.rmtree(project / "timelapse_parts", ignore_errors=True)
            (project / "timelapse.mp4").unlink(missing_ok=True)
        if name == "splat":  # no checkpoint to resume from
            shutil.rmtree(project / "splat", ignore_errors=True)
        r = run_measured(cmds[name])  # raises, with the command's output, when it fails
        r["load_average"] = round(os.getloadavg()[0], 2)
        if name == "splat":
            r["steps"] = SPLAT_STEPS
        r.pop("report", None)
        out[name] = r
        print(f"  {name:<11} {r['seconds']:9.2f} s  peak {r['peak_rss_mb']:8.1f} MB", flush=True)
    return out


def with_remeasured(row: dict, new: dict, note: str) -> dict:
    """``row`` with the stages in ``new`` replaced (the earlier records kept in ``stages_history``), its total
    and peak summed again, and what was measured again, when and why, in ``remeasured``."""
    row = dict(row)
    stages = dict(row["stages"])
    history = dict(row.get("stages_history", {}))
    for name, rec in new.items():
        history.setdefault(name, []).append(stages[name])
        stages[name] = {**{k: v for k, v in rec.items() if k != "tail"}, "remeasured": True}
    row["stages"], row["stages_history"] = stages, history
    earlier = row["pipeline_seconds"]
    row["pipeline_seconds"] = sum(v["seconds"] for v in stages.values())
    row["peak_rss_mb"] = max(v["peak_rss_mb"] for v in stages.values())
    row.setdefault("remeasured", []).append({
        "stages": list(new), "at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "note": note,
        "pipeline_seconds_before": earlier, "machine": machine_info()})
    return row


def widgets_on_project(ctx, project: Path, repeats: int = 3) -> dict:
    """First render (page clock, from Lab's run-cell command) of the explorer, the label tool (and until its
    thumbnails in view are shown, made from the photos), the graph view and the App on a finished scale
    project, cold: its cached graph layout and thumbnails removed first, so the first build computes them as a
    user's first one does. Also the explorer's brush-to-kernel latency, the App's brush-to-every-view latency
    (the grid, the graph and the scrubber's step list showing the explorer's new selection, and the graph's next
    WebGL frame; page clock) and, for the graph view, the first build's Python seconds with the layout and a
    zoom step's redraw (in full, and at the level of detail it draws while the user pans)."""
    from app import MARK as APP_MARK  # the brush's start on the page clock and the graph's frame count then
    from harness import panel_point, real_errors
    from widgets import BRUSH_BOXES, brush_to_kernel_ms
    from widgets_ii import graph_redraw_ms

    from ptl_core.project import Project
    from ptl_core.registration import cached_layout

    proj = Project(project)
    shutil.rmtree(proj.thumbnails_dir, ignore_errors=True)
    # the graph view's layout as `ptl register` writes it (timed here: a project registered before it did so
    # has none, or a stale one)
    t0 = time.perf_counter()
    cached_layout(proj)
    layout_s = time.perf_counter() - t0
    n = len(proj.read("catalog"))
    out: dict = {"photos": n, "sessions": int(proj.read("catalog")["session"].nunique())}
    root = str(project)

    nb = ctx.lab.open_notebook(["import time\nfrom ptl_widgets import SampleExplorer",
                                f"_t = time.time(); ex = SampleExplorer({root!r}); _py = time.time() - _t\nex"],
                               name=f"scale_explorer_{n}.ipynb")
    nb.run_cell(0)
    first = nb.run_cell(1, wait_for=WIDGET_ROOTS["explorer"], timeout_s=600)
    nb.execute("_sel_times = []\nex.observe(lambda c: _sel_times.append(time.time()), 'selected_ids')")
    brush = brush_to_kernel_ms(nb, EXPLORER_PANEL, BRUSH_BOXES[:max(1, repeats)], timeout_s=300)
    out["explorer"] = {"first_render_ms": round(first, 1), "python_build_s": round(nb.eval("_py"), 2),
                       "brush_to_python_ms": round(float(np.median(brush)), 1),
                       "brush_to_python_all_ms": [round(v, 1) for v in brush],
                       "selected_after_last_brush": int(nb.eval("len(ex.selected_ids)")),
                       "console_errors": real_errors(nb.console_errors)}
    ctx.lab.close()

    nb = ctx.lab.open_notebook(["import time\nfrom ptl_widgets import LabelTool",
                                f"_t = time.time(); tool = LabelTool({root!r}); _py = time.time() - _t\ntool"],
                               name=f"scale_labeltool_{n}.ipynb")
    nb.run_cell(0)
    nb.page.evaluate(WATCH_THUMBS, [".ptl-labeltool", 600_000])
    first = nb.run_cell(1, wait_for=WIDGET_ROOTS["labeltool"], timeout_s=600)
    thumbs_ms, tiles = nb.page.wait_for_function("() => window.__ptlThumbs", timeout=600_000).json_value()
    out["labeltool"] = {"first_render_ms": round(first, 1), "python_build_s": round(nb.eval("_py"), 2),
                        "tiles_in_page": tiles,
                        "thumbnails_in_view_shown_ms": None if thumbs_ms is None else round(thumbs_ms, 1),
                        "thumbnails_made": len(list(proj.thumbnails_dir.rglob("*.jpg"))),
                        "console_errors": real_errors(nb.console_errors)}
    ctx.lab.close()

    nb = ctx.lab.open_notebook(["import time\nfrom ptl_widgets.graphview import AlignmentGraphView",
                                f"_t = time.time(); view = AlignmentGraphView({root!r}); _py = time.time() - _t\n"
                                "view"], name=f"scale_graph_{n}.ipynb")
    nb.run_cell(0)
    first = nb.run_cell(1, wait_for=WIDGET_ROOTS["graph"], timeout_s=900)
    py_first = nb.eval("_py")
    warm = nb.eval(f"(lambda t: (AlignmentGraphView({root!r}), time.time() - t)[1])(time.time())", timeout_s=900)
    edges = nb.eval("len(view.edge_in_tree)")  # uint8 a verified edge
    redraw, redraw_lod = graph_redraw_ms(nb.page, max(3, repeats))
    out["graph"] = {"first_render_ms": round(first, 1), "python_build_s": round(py_first, 2),
                    "python_build_s_again": round(warm, 2), "layout_written_by_register_s": round(layout_s, 2),
                    "edges": edges,
                    "redraw_ms": round(float(np.median(redraw)), 1),
                    "redraw_while_panning_ms": round(float(np.median(redraw_lod)), 1),
                    "js_render_ms": round(float(nb.wait_for("view.render_ms", timeout_s=120)), 1),
                    "console_errors": real_errors(nb.console_errors)}
    ctx.lab.close()

    nb = ctx.lab.open_notebook(["import time\nfrom ptl_widgets import App",
                                f"_t = time.time(); app = App({root!r}); _py = time.time() - _t\napp"],
                               name=f"scale_app_{n}.ipynb")
    nb.run_cell(0)
    first = nb.run_cell(1, wait_for=WIDGET_ROOTS["app"], timeout_s=900)
    page = nb.page
    page.wait_for_timeout(1000)
    views, frames, counts = [], [], []
    for x0, y0, x1, y1 in BRUSH_BOXES[:max(1, repeats)]:
        ax, ay = panel_point(page, APP_PANEL, x0, y0)
        bx, by = panel_point(page, APP_PANEL, x1, y1)
        page.mouse.move(ax, ay)
        page.mouse.down()
        page.mouse.move(bx, by, steps=4)
        page.evaluate(APP_MARK)
        page.mouse.up()
        v, f, c = page.evaluate(APP_WAIT, [counts[-1] if counts else ""])
        views.append(v)
        frames.append(f)
        counts.append(c)
        page.wait_for_timeout(500)
    ok = [v for v in views if v is not None]
    okf = [f for f in frames if f is not None]
    out["app"] = {"first_render_ms": round(first, 1), "python_build_s": round(nb.eval("_py"), 2),
                  "brush_to_views_ms": round(float(np.median(ok)), 1) if ok else None,
                  "brush_to_graph_frame_ms": round(float(np.median(okf)), 1) if okf else None,
                  "brush_to_views_all_ms": [None if v is None else round(v, 1) for v in views],
                  "selected_per_brush": counts, "console_errors": real_errors(nb.console_errors)}
    ctx.lab.close()
    return out


def record_widgets(measured: dict, config: RunConfig | None = None) -> None:
    """Merge widget timings into scale.json: each size's ``widgets`` (in ``config``'s rows) and, for the
    defaults, their growth exponents over N."""
    config = config or RunConfig()
    res = read_results(OUT)
    sizes = dict(results_rows(res, config))
    for n, r in measured.items():
        sizes.setdefault(n, {})["widgets"] = r
    if not config.default:  # no growth exponents over another configuration's few sizes
        write_results(OUT, with_rows(res, config, sizes))
        return
    res["sizes"] = sizes
    pts = sorted((v["widgets"] for v in sizes.values() if "widgets" in v), key=lambda r: r["photos"])
    if len(pts) >= 2:
        ns = [r["photos"] for r in pts]
        res["widget_growth_exponents"] = {w: slope(ns, [max(r[w]["first_render_ms"], 1e-3) for r in pts])
                                          for w in ("explorer", "labeltool", "graph", "app")}
        print("  widget first-render growth (ms ~ N^e):",
              json.dumps({k: round(v, 2) for k, v in res["widget_growth_exponents"].items()}))
    write_results(OUT, res)


def widgets_stage(sizes: list[int], work: Path, repeats: int = 3) -> dict:
    """``widgets_on_project`` for each finished size-N project under ``work``, in one lab and browser."""
    from widgets import bench_context, chromium_version

    out: dict = {}
    with bench_context(sizes, repeats, None, "ptl-scale-widgets-") as ctx:
        for n in sizes:
            project = work / f"n{n}" / "project"
            if not (project / "registration.parquet").exists():
                print(f"  widgets at N ~ {n}: skipped, no finished project at {project}")
                continue
            t0 = time.perf_counter()
            r = widgets_on_project(ctx, project, repeats)
            r["seconds"] = round(time.perf_counter() - t0, 1)
            r["machine"] = machine_info(browser=chromium_version())
            out[str(n)] = r
            lt = r["labeltool"]
            print(f"  widgets at {r['photos']} photos: explorer {r['explorer']['first_render_ms']:.0f} ms "
                  f"(brush {r['explorer']['brush_to_python_ms']:.0f} ms), label tool {lt['first_render_ms']:.0f} "
                  f"ms ({lt['thumbnails_in_view_shown_ms']} ms with its {lt['tiles_in_page']} thumbnails), graph "
                  f"{r['graph']['first_render_ms']:.0f} ms (Python {r['graph']['python_build_s']:.1f} s; the "
                  f"layout `ptl register` writes {r['graph']['layout_written_by_register_s']:.1f} s), app "
                  f"{r['app']['first_render_ms']:.0f} ms (brush to every view {r['app']['brush_to_views_ms']} ms)",
                  flush=True)
    return out


def workers_compare(n: int, work: Path) -> dict:
    """Extraction + matching from an empty database: one process, 1 dask worker, 2 dask workers."""
    src = work / f"n{n}" / "project"
    out: dict = {}
    for label, workers in (("one_process", 0), ("workers_1", 1), ("workers_2", 2)):
        dst = work / f"n{n}" / f"project_{label}"
        if dst.exists():
            shutil.rmtree(dst)
        dst.mkdir(parents=True)
        for f in ("project.json", "catalog.parquet", "labels.parquet"):
            if (src / f).exists():
                shutil.copy2(src / f, dst / f)
        r = run_measured(py(REGISTER, dst, "norefine", workers))
        rep = r["report"]
        out[label] = {"seconds": rep["timings"]["extract"] + rep["timings"]["match"],
                      "extract_s": rep["timings"]["extract"], "match_s": rep["timings"]["match"],
                      "peak_rss_mb": r["peak_rss_mb"], "process_seconds": r["seconds"],
                      **{k: rep["counts"].get(k) for k in ("tasks", "bytes_moved", "driver_s", "pairs_matched",
                                                           "extracted")}}
        print(f"  {label:<12} extract {rep['timings']['extract']:7.1f} s, match {rep['timings']['match']:7.1f} s, "
              f"tasks {rep['counts'].get('tasks')}, peak {r['peak_rss_mb']:.0f} MB")
        shutil.rmtree(dst)
    one, w1, w2 = out["one_process"], out["workers_1"], out["workers_2"]
    out["speedup_2_vs_1"] = w1["seconds"] / w2["seconds"]
    out["overhead_per_task_s"] = (w1["seconds"] - one["seconds"]) / max(1, w1["tasks"])
    out["bytes_per_photo"] = w2["bytes_moved"] / max(1, w2["extracted"])
    out["driver_s_per_photo"] = w2["driver_s"] / max(1, w2["extracted"])
    print(f"  speed-up 2 vs 1 workers {out['speedup_2_vs_1']:.2f}x, overhead per task "
          f"{out['overhead_per_task_s']:.3f} s, {out['bytes_per_photo'] / 1e6:.2f} MB per photo through the driver")
    return out


def projection(res: dict, cmp: dict, n: int, photos: int = 100_000, nodes: int = 16, cores: int = 16) -> dict:
    """How a ``photos`` project would split over ``nodes`` x ``cores``, from the per-task costs measured at ``n``."""
    r = res[str(n)]
    cpus = os.cpu_count() or 1
    w = cmp["one_process"]
    ext_core_s = w["extract_s"] * cpus / r["photos"]  # core-seconds per photo on this machine
    match_core_s = w["match_s"] * cpus / max(1, w["pairs_matched"])  # per pair
    ppp = r["pairs_per_photo"]
    per_photo_core_s = ext_core_s + ppp * match_core_s
    tasks = math.ceil(photos / 8) + math.ceil(photos * ppp / 200)
    # an overhead below the machine's noise can come out negative: count it as none
    overhead = max(0.0, cmp["overhead_per_task_s"])
    cluster_s = photos * per_photo_core_s / (nodes * cores) + tasks * overhead / (nodes * cores)
    driver_s = photos * cmp["driver_s_per_photo"]
    # the driver's own stages, extrapolated with their measured growth
    exps = growth(res)
    driver_stages = {}
    for k in ("graph", "refinement"):
        t, e = r["stages"][k]["seconds"], exps.get(k)
        driver_stages[k] = t * (photos / r["photos"]) ** (e if e is not None else 1.0)
    return {"label": "projection (computed from measured per-task costs, not run)", "photos": photos,
            "nodes": nodes, "cores_per_node": cores, "from_n": n, "tasks": tasks, "overhead_per_task_s_used": overhead,
            "core_s_per_photo_extract": ext_core_s, "core_s_per_pair_match": match_core_s, "pairs_per_photo": ppp,
            "bytes_moved_per_photo": cmp["bytes_per_photo"], "bytes_moved_total_gb": photos * cmp["bytes_per_photo"]
            / 1e9, "cluster_wall_s": cluster_s, "driver_merge_s": driver_s,
            "driver_graph_refinement_s": driver_stages, "growth_exponents_used": exps}


def results_rows(results: dict, config: RunConfig) -> dict:
    """The rows by N that runs with ``config`` write: ``sizes`` for the defaults, else that configuration's."""
    if config.default:
        return results.get("sizes", {})
    return results.get("configurations", {}).get(config.label, {}).get("sizes", {})


def with_rows(results: dict, config: RunConfig, rows: dict) -> dict:
    """``results`` with ``rows`` as ``config``'s rows (and, for the defaults, their growth exponents)."""
    if config.default:
        return {**results, "sizes": rows, "growth_exponents": growth(rows)}
    configs = dict(results.get("configurations", {}))
    configs[config.label] = {"extractor": config.extractor, "pairs": config.pairs, "sizes": rows}
    return {**results, "configurations": configs}


def growth(res: dict) -> dict:
    """Least-squares slope of log(seconds) on log(photos) per stage, over every N in ``res``."""
    sizes = sorted((v for k, v in res.items() if k.isdigit() and "photos" in v), key=lambda v: v["photos"])
    out = {}
    if len(sizes) < 2:
        return out
    ns = [v["photos"] for v in sizes]
    for stage in STAGES:
        ys = [v["stages"].get(stage, {}).get("seconds") for v in sizes]
        if any(y is None or y <= 0 for y in ys):
            continue
        out[stage] = slope(ns, ys)
    out["pipeline"] = slope(ns, [v["pipeline_seconds"] for v in sizes])
    out["peak_rss"] = slope(ns, [v["peak_rss_mb"] for v in sizes])
    return out


def slope(ns: list[float], ys: list[float]) -> float:
    """Least-squares slope of log(ys) on log(ns): the exponent e of ys ~ ns^e."""
    return float(np.polyfit(np.log(ns), np.log(ys), 1)[0])


PAIR_SIZES = (250, 1000, 2500, 10_000, 100_000)


def synthetic_catalog(n: int, seed: int = 0):
    """About ``n`` photos in sessions as ``ptl synth`` makes them: a primary and 1-4 secondaries (uniform)."""
    import pandas as pd

    rng = np.random.default_rng(seed)
    sizes = 1 + rng.integers(1, 5, size=int(n / 3.0) + 10)
    sizes = sizes[:int(np.searchsorted(np.cumsum(sizes), n)) + 1]
    session = np.repeat(np.arange(len(sizes)), sizes)
    first = np.r_[True, session[1:] != session[:-1]]
    return pd.DataFrame({"image_id": np.arange(len(session)), "session": session, "is_primary": first})


def pair_scaling(res: dict, sizes=PAIR_SIZES) -> dict:
    """``pairs_for_sessions`` alone (default settings) on synthetic catalogs of ``sizes`` photos: pairs per photo
    and seconds, and matching time projected from the largest measured run's seconds per matched pair."""
    from ptl_core.registration import PairOptions
    from ptl_core.registration.pairs import pairs_for_sessions

    po = PairOptions()
    measured = sorted((v["photos"], v) for k, v in res.items() if k.isdigit())
    per_pair = None
    if measured:
        n_m, v = measured[-1]
        per_pair = v["stages"]["matching"]["seconds"] / max(1, v["pairs_selected"])
    rows = {}
    for n in sizes:
        cat = synthetic_catalog(n)
        t = time.perf_counter()
        pairs = pairs_for_sessions(cat, po.session_window, po.secondary_window, po.global_primaries)
        secs = time.perf_counter() - t
        row = {"photos": len(cat), "sessions": int(cat["session"].nunique()), "pairs": len(pairs),
               "pairs_per_photo": len(pairs) / len(cat), "pairs_seconds": secs}
        if per_pair is not None:
            row["matching_seconds_projected"] = len(pairs) * per_pair
        rows[str(n)] = row
        print(f"  {len(cat):>7} photos {row['sessions']:>6} sessions: {len(pairs):>9} pairs, "
              f"{row['pairs_per_photo']:6.2f} pairs/photo, selection {secs:7.2f} s"
              + (f", matching ~{row['matching_seconds_projected'] / 3600:7.2f} h" if per_pair else ""))
    return {"label": "pair selection alone on synthetic catalogs (1 + U{1..4} photos a session, default "
                     "PairOptions); matching time projected, not run",
            "settings": {"session_window": po.session_window, "secondary_window": po.secondary_window,
                         "global_primaries": po.global_primaries},
            "matching_s_per_pair_used": per_pair, "from_n": measured[-1][0] if measured else None,
            "sizes": rows, "machine": machine_info()}


def unregistered_copy(src: Path, dst: Path, *also: str) -> None:
    """A copy of project ``src`` at ``dst`` without its registration and what is made from it (panoramas,
    time-lapse, model, caches, the pair record), so that ``register`` there starts from scratch; ``also``:
    more names to leave out (glob patterns)."""
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns(
        "panoramas", "panoramas.parquet", "registration.parquet", "timelapse*", "splat", "thumbnails",
        "pairs.json", "refined.json", "layout.parquet", *also))


def synth_and_ingest(work: Path, sessions: int) -> tuple[Path, Path]:
    """The ``scale`` preset with ``sessions`` sessions in ``work/photos`` (kept when already there) and its
    catalog in the project ``work/base`` (ingested once); returns both folders."""
    photos, base = work / "photos", work / "base"
    subprocess.run(["ptl", "synth", photos, "--preset", "scale", "--sessions", str(sessions), "--workers", "2",
                    "--quiet"], check=True)
    if not (base / "catalog.parquet").exists():
        shutil.rmtree(base, ignore_errors=True)
        subprocess.run(["ptl", "ingest", photos / "images", base, "--quiet"], check=True)
    return photos, base


def unmatched_copy(src: Path, dst: Path) -> None:
    """:func:`unregistered_copy` with every match and two-view geometry deleted too (the features kept), so
    that ``register`` there matches every pair again."""
    import sqlite3

    unregistered_copy(src, dst)
    con = sqlite3.connect(dst / "colmap.db")
    try:  # closed before COLMAP opens the file: two connections of one process must not overlap
        for table in ("matches", "two_view_geometries"):
            con.execute(f"DELETE FROM {table}")
        con.commit()
    finally:
        con.close()


def pair_sweep(n: int, work: Path, settings: list[tuple[int, int, int]]) -> dict:
    """Fewer pairs against accuracy, on the size-``n`` project of a finished run (its matches in ``colmap.db``).

    Per (session_window, secondary_window, global_primaries): a copy of the project whose database keeps the
    matches of only the pairs those settings select (with the primaries the finished run chose by centrality),
    registered from scratch with them (a pair they select that the default did not is matched now, timed);
    pairs per photo, the registration's seconds, sessions within 2 px, and the matching those pairs would take
    at 10k photos at the finished run's seconds per pair (projected, not run).
    """
    import sqlite3

    import pycolmap

    from ptl_core.project import Project
    from ptl_core.registration import RegistrationOptions, register
    from ptl_core.registration.database import database_images
    from ptl_core.registration.pairs import PairOptions, pairs_for_sessions

    src = work / f"n{n}" / "project"
    photos = work / f"n{n}" / "photos"
    base = work / f"n{n}" / "pair_sweep"
    shutil.rmtree(base, ignore_errors=True)
    proj = Project(src)
    reg = proj.read("registration")
    cat = proj.read("catalog").drop(columns="is_primary").merge(reg[["image_id", "is_primary"]], on="image_id")
    # the database names its images <image_id>.<ext> (features.NAMING); its own ids differ
    colmap_id = {int(name.split(".")[0]): int(i) for name, i in database_images(src / "colmap.db").items()}
    size = read_results(OUT).get("sizes", {}).get(str(n), {})
    s_per_pair = size["stages"]["matching"]["seconds"] / size["pairs_selected"]
    out: dict = {"label": f"fewer pairs against accuracy at N={n}: the database pruned to the pairs each setting "
                          "selects, registered from scratch", "photos": len(cat),
                 "matching_s_per_pair": s_per_pair}
    for sw, sec, gp in settings:
        key = f"{sw},{sec},{gp}"
        pairs = pairs_for_sessions(cat, sw, sec, gp)
        keep = {pycolmap.image_pair_to_pair_id(*sorted((colmap_id[int(a)], colmap_id[int(b)])))
                for a, b in pairs if int(a) in colmap_id and int(b) in colmap_id}
        d = base / key.replace(",", "_")
        unregistered_copy(src, d)
        with sqlite3.connect(d / "colmap.db") as con:
            con.execute("CREATE TEMP TABLE keep (pair_id INTEGER PRIMARY KEY)")
            con.executemany("INSERT INTO keep VALUES (?)", ((int(k),) for k in keep))
            for table in ("matches", "two_view_geometries"):
                con.execute(f"DELETE FROM {table} WHERE pair_id NOT IN (SELECT pair_id FROM keep)")
        q = Project(d)
        options = RegistrationOptions(pairs=PairOptions(session_window=sw, secondary_window=sec,
                                                        global_primaries=gp))
        t = time.perf_counter()
        r = register(q, options)
        seconds = time.perf_counter() - t
        a = accuracy(d, photos)
        per_photo = len(pairs) / len(cat)
        out[key] = {"pairs": len(pairs), "pairs_per_photo": per_photo, "pairs_matched_now": r.counts["pairs_matched"],
                    "register_s": seconds, "timings": r.timings, "accuracy": a,
                    "matching_10k_projected_min": per_photo * 10_000 * s_per_pair / 60,
                    "load_average": os.getloadavg()[0]}
        print(f"  session_window {sw}, secondary_window {sec}, global_primaries {gp}: {len(pairs)} pairs "
              f"({per_photo:.1f} a photo, {r.counts['pairs_matched']} matched now); register {seconds:.0f} s; "
              f"{a['sessions_within_2px']}/{a['sessions']} sessions within 2 px (median {a['median_error_px']:.2f} "
              f"px); matching at 10k {out[key]['matching_10k_projected_min']:.0f} min projected", flush=True)
        shutil.rmtree(d)
    shutil.rmtree(base)
    out["machine"] = machine_info()
    return out


def feature_sweep(n: int, work: Path, sizes: list[int], pairs: tuple[int, int, int]) -> dict:
    """Fewer pixels for SIFT against accuracy, on the size-``n`` project of a finished run.

    Per ``max_image_size``: a copy of the project with an empty database, features extracted at that size
    (timed), then registered with the pair settings ``pairs`` (session_window, secondary_window,
    global_primaries), its matching timed; sessions within 2 px, and both stages projected to 10k photos
    from their seconds per photo.
    """
    from ptl_core.project import Project
    from ptl_core.registration import FeatureOptions, RegistrationOptions, register
    from ptl_core.registration.database import keypoint_counts
    from ptl_core.registration.features import extract_features
    from ptl_core.registration.pairs import PairOptions

    src = work / f"n{n}" / "project"
    photos = work / f"n{n}" / "photos"
    base = work / f"n{n}" / "feature_sweep"
    shutil.rmtree(base, ignore_errors=True)
    sw, sec, gp = pairs
    out: dict = {"label": f"SIFT at max_image_size px against accuracy at N={n} (a fresh database each), pairs "
                          f"session_window {sw}, secondary_window {sec}, global_primaries {gp}"}
    for size in sizes:
        d = base / f"size_{size}"
        unregistered_copy(src, d, "colmap.db*")
        q = Project(d)
        cat = q.read("catalog")
        t = time.perf_counter()
        rep = extract_features(q, cat, FeatureOptions(max_image_size=size))
        extract_s = time.perf_counter() - t
        kp = np.array(list(keypoint_counts(q.colmap_db).values()))
        options = RegistrationOptions(features=FeatureOptions(max_image_size=size),
                                      pairs=PairOptions(session_window=sw, secondary_window=sec, global_primaries=gp))
        t = time.perf_counter()
        r = register(q, options)
        register_s = time.perf_counter() - t
        a = accuracy(d, photos)
        out[str(size)] = {"photos": len(cat), "extracted": len(rep.extracted), "extract_s": extract_s,
                          "keypoints_median": float(np.median(kp)), "register_s": register_s,
                          "timings": r.timings, "pairs_selected": r.counts["pairs_selected"], "accuracy": a,
                          "features_10k_projected_min": extract_s / len(cat) * 10_000 / 60,
                          "matching_10k_projected_min": r.timings["match"] / len(cat) * 10_000 / 60,
                          "load_average": os.getloadavg()[0]}
        print(f"  max_image_size {size}: extraction {extract_s:.0f} s ({np.median(kp):.0f} keypoints a photo), "
              f"matching {r.timings['match']:.0f} s, register {register_s:.0f} s; {a['sessions_within_2px']}/"
              f"{a['sessions']} sessions within 2 px (median {a['median_error_px']:.2f} px); at 10k: features "
              f"{out[str(size)]['features_10k_projected_min']:.0f} min, matching "
              f"{out[str(size)]['matching_10k_projected_min']:.0f} min", flush=True)
        shutil.rmtree(d)
    shutil.rmtree(base)
    out["machine"] = machine_info()
    return out


def keep_sweep(n: int, work: Path, tolerances=(0.05, 0.25, 1.0, 2.0)) -> dict:
    """The re-run's local refinement, and a joint one's ``keep_within_px``, against what it stitches again, on
    the size-``n`` project of a finished run.

    The project without its last session is registered and stitched (its matches are all in ``colmap.db``
    already, so registration times here are the graph and the solve only); then a copy gets the last session
    back and is registered (the default: a local refinement) and stitched again, and so, per tolerance, with
    every image refined jointly (``--refine-all``): images kept and moved, sessions stitched again, accuracy.
    """
    from ptl_core.project import Project
    from ptl_core.registration import RegistrationOptions, register
    from ptl_core.stitch import Stitcher

    src = work / f"n{n}" / "project"
    base = work / f"n{n}" / "keep_sweep"
    shutil.rmtree(base, ignore_errors=True)
    skip = shutil.ignore_patterns("panoramas", "panoramas.parquet", "registration.parquet", "timelapse.mp4",
                                  "splat", "thumbnails", "pairs.json")
    old = base / "old"
    shutil.copytree(src, old, ignore=skip)
    p = Project(old)
    full = p.read("catalog")
    last = full["session"].max()
    p.write("catalog", full[full["session"] < last])
    register(p, RegistrationOptions())
    Stitcher().run(p, progress=False)
    out: dict = {"label": f"re-run with the last session added back: local refinement (the default), then joint "
                          f"by keep_within_px (N={n}; matches already in the database)",
                 "photos_added": int((full["session"] == last).sum())}
    runs = [("local", RegistrationOptions())] + [
        (f"{tol:g}", RegistrationOptions(keep_within_px=tol, local_refine_fraction=0.0)) for tol in tolerances]
    for key, options in runs:
        d = base / f"keep_{key}"
        shutil.copytree(old, d, symlinks=True)
        q = Project(d)
        q.write("catalog", full)
        t = time.perf_counter()
        r = register(q, options)
        reg_s = time.perf_counter() - t
        st = Stitcher().run(q, progress=False)
        c = r.counts
        a = accuracy(d, work / f"n{n}" / "photos")
        out[key] = {"register_s": reg_s, "solve_s": r.timings["solve"], "refine_scope": c["refine_scope"],
                    "kept": c["kept_from_before"], "moved": c["moved_since_before"],
                    "largest_move_px": c["largest_move_px"], "sessions_restitched": len(st.stitched),
                    "sessions_up_to_date": len(st.up_to_date), "stitch_s": st.seconds, "accuracy": a,
                    "load_average": os.getloadavg()[0]}
        what = "local refinement" if key == "local" else f"joint, keep_within {key} px"
        print(f"  {what}: kept {c['kept_from_before']}, moved {c['moved_since_before']} (largest "
              f"{c['largest_move_px']:.3f} px); stitched {len(st.stitched)} sessions again, "
              f"{len(st.up_to_date)} up to date; register {reg_s:.1f} s, stitch {st.seconds:.1f} s; "
              f"{a['sessions_within_2px']}/{a['sessions']} sessions within 2 px")
        shutil.rmtree(d)
    shutil.rmtree(base)
    out["machine"] = machine_info()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="250,1000", help="photo counts, e.g. 250,1000,2500,10000")
    ap.add_argument("--work", type=Path, default=Path(os.environ.get("TMPDIR", "/tmp")) / "ptl_scale")
    ap.add_argument("--workers-at", type=int, default=None, metavar="N",
                    help="also compare 1 and 2 dask workers at this N (one of --sizes)")
    ap.add_argument("--synth-workers", type=int, default=1,
                    help="processes of `ptl synth` (the photos are the same; its peak sums their RSS)")
    ap.add_argument("--reuse-photos", action="store_true",
                    help="keep the photos an earlier run at the same N generated under --work (not timed again)")
    ap.add_argument("--resume", action="store_true",
                    help="go on with an earlier, stopped run at each size under --work (its run_state.json): "
                         "finished stages are kept, a stopped one goes on, its seconds summed (stop with SIGTERM)")
    ap.add_argument("--no-incremental", action="store_true")
    ap.add_argument("--extractor", choices=("colmap", "opencv"), default="colmap",
                    help="the main run's SIFT (rows recorded under `configurations` unless the default)")
    ap.add_argument("--pairs", default=None, metavar="SW,SEC,GP",
                    help="the main run's session_window,secondary_window,global_primaries (default: PairOptions')")
    ap.add_argument("--no-splat", action="store_true")
    ap.add_argument("--pairs-only", action="store_true",
                    help="only the pair-count pass (pairs_for_sessions on synthetic catalogs, no photos)")
    ap.add_argument("--keep-tolerances", default="0.05,0.25,1,2",
                    help="--keep-sweep: the keep_within_px values of the joint re-runs (default %(default)s)")
    ap.add_argument("--widgets", action="store_true",
                    help="also time the widgets' first render in JupyterLab + Chromium on each size's project")
    ap.add_argument("--widgets-only", action="store_true",
                    help="only the widget timings, on the finished projects of --sizes under --work")
    ap.add_argument("--pair-sweep", type=int, default=None, metavar="N",
                    help="only the pair-selection sweep on the finished size-N project under --work")
    ap.add_argument("--pair-settings", default="20,4,25;10,2,25;10,2,10;5,1,10",
                    help="--pair-sweep: session_window,secondary_window,global_primaries;... (default %(default)s)")
    ap.add_argument("--feature-sweep", type=int, default=None, metavar="N",
                    help="only the SIFT image-size sweep on the finished size-N project under --work")
    ap.add_argument("--feature-sizes", default="1024,768",
                    help="--feature-sweep: max_image_size values (default %(default)s)")
    ap.add_argument("--feature-pairs", default="10,2,10",
                    help="--feature-sweep: the pair settings of its registrations (default %(default)s)")
    ap.add_argument("--incremental-again", type=int, default=None, metavar="N",
                    help="only a further incremental run on the finished size-N project under --work: the "
                         "held-back photos again, --days later, as a new session; replaces the size's "
                         "`incremental` (the earlier one goes to `incremental_history`)")
    ap.add_argument("--days", type=int, default=7, help="--incremental-again: days after the held-back session")
    ap.add_argument("--code-note", default="",
                    help="--incremental-again, --remeasure: which code it ran with, for the record")
    ap.add_argument("--remeasure", default=None, metavar="STAGES",
                    help="only these stages (of stitching,timelapse,splat) again on the finished project of the one "
                         "size in --sizes, their work redone; they replace the row's (the earlier ones go to "
                         "`stages_history`), and the total is summed again")
    ap.add_argument("--keep-sweep", type=int, default=None, metavar="N",
                    help="only the keep_within_px sweep on the finished size-N project under --work")
    args = ap.parse_args()
    # SIGTERM as an exception, so that a resumable run records how long its stopped stage ran
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(f"scale.py: stopped by SIGTERM at {time.ctime()}"))
    config = RunConfig(args.extractor, None if args.pairs is None else tuple(int(v) for v in args.pairs.split(",")))
    if args.feature_sweep is not None:
        print(f"\n=== SIFT image-size sweep at N ~ {args.feature_sweep}")
        sweep = feature_sweep(args.feature_sweep, args.work, [int(v) for v in args.feature_sizes.split(",")],
                              tuple(int(v) for v in args.feature_pairs.split(",")))
        write_results(OUT, {"feature_sweep": {**read_results(OUT).get("feature_sweep", {}),
                                              str(args.feature_sweep): sweep}}, merge=True)
        return
    if args.pair_sweep is not None:
        print(f"\n=== pair-selection sweep at N ~ {args.pair_sweep}")
        settings = [tuple(int(v) for v in t.split(",")) for t in args.pair_settings.split(";")]
        sweep = pair_sweep(args.pair_sweep, args.work, settings)
        write_results(OUT, {"pair_sweep": {**read_results(OUT).get("pair_sweep", {}), str(args.pair_sweep): sweep}},
                      merge=True)
        return
    if args.incremental_again is not None:
        n = str(args.incremental_again)
        print(f"\n=== one more session added at N ~ {n}")
        inc = incremental_again(args.incremental_again, args.work, args.days, config)
        inc["machine"], inc["code_note"] = machine_info(), args.code_note
        old = read_results(OUT)
        rows = dict(results_rows(old, config))
        row = rows.get(n)
        if row is None:
            raise SystemExit(f"{OUT}: no size {n} ({config.label}) to add the incremental run to")
        if "incremental" in row:
            row.setdefault("incremental_history", []).append(row["incremental"])
        row["incremental"] = inc
        write_results(OUT, with_rows(old, config, rows))
        return
    if args.remeasure:
        names = [v.strip() for v in args.remeasure.split(",") if v.strip()]
        bad = sorted(set(names) - set(REMEASURABLE))
        if bad or len(args.sizes.split(",")) != 1:
            raise SystemExit(f"--remeasure takes some of {', '.join(REMEASURABLE)} (not {bad}) and one --sizes")
        n = args.sizes.strip()
        rows = dict(results_rows(read_results(OUT), config))
        if n not in rows:
            raise SystemExit(f"{OUT}: no size {n} ({config.label}) whose stages to measure again")
        print(f"\n=== {', '.join(names)} measured again at N ~ {n}")
        new = remeasure_stages(int(n), args.work, names)
        old = read_results(OUT)
        rows = dict(results_rows(old, config))
        rows[n] = with_remeasured(rows[n], new, args.code_note)
        write_results(OUT, with_rows(old, config, rows))
        r = rows[n]
        before = r["remeasured"][-1]["pipeline_seconds_before"]
        print(f"  all stages now {r['pipeline_seconds']:.0f} s (before {before:.0f} s), peak {r['peak_rss_mb']:.0f} MB")
        return
    if args.keep_sweep is not None:
        print(f"\n=== keep_within_px sweep at N ~ {args.keep_sweep}")
        sweep = keep_sweep(args.keep_sweep, args.work, tuple(float(t) for t in args.keep_tolerances.split(",")))
        sweeps = {**read_results(OUT).get("keep_sweep", {}), str(args.keep_sweep): sweep}  # other sizes stay
        write_results(OUT, {"keep_sweep": sweeps}, merge=True)
        return
    sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
    if args.widgets_only:
        print("\n=== widgets on the finished projects")
        record_widgets(widgets_stage(sizes, args.work), config)
        return
    try:
        import torch  # noqa: F401
        splat = not args.no_splat
    except ImportError:
        splat = False
    old = read_results(OUT)
    res = dict(results_rows(old, config))
    if config.default:
        print("\n=== pair selection alone (synthetic catalogs)")
        old["pair_scaling"] = pair_scaling(res)
        write_results(OUT, old)
    if args.pairs_only:
        return
    progress_key = "in_progress" if config.default else f"in_progress ({config.label})"
    for n in sizes:
        t0 = time.perf_counter()
        try:
            res[str(n)] = one_size(n, args.work, not args.no_incremental, splat, args.reuse_photos,
                                   args.synth_workers, args.resume, config)
        except (SystemExit, KeyboardInterrupt):
            if args.resume:  # what the stopped run has measured so far goes into the results file too
                write_results(OUT, {progress_key: {**read_results(OUT).get(progress_key, {}),
                                                   str(n): run_progress(args.work / f"n{n}")}}, merge=True)
            raise
        old.get(progress_key, {}).pop(str(n), None)  # finished: its row is with the others now
        res[str(n)]["benchmark_seconds"] = time.perf_counter() - t0
        if args.resume:
            res[str(n)]["benchmark_seconds_note"] = "the last sitting alone; the stages' seconds sum every sitting"
        res[str(n)]["machine"] = machine_info()
        write_results(OUT, with_rows(old, config, res))
    result = with_rows(old, config, res)
    if args.workers_at is not None:
        print(f"\n=== dask workers at N ~ {args.workers_at}")
        cmp = workers_compare(args.workers_at, args.work)
        cmp["machine"] = machine_info()
        result["workers"] = {str(args.workers_at): cmp}
        result["projection_100k_16_nodes"] = projection(res, cmp, args.workers_at)
        p = result["projection_100k_16_nodes"]
        print(f"  projection (not run): 100k photos on 16 nodes x 16 cores: cluster {p['cluster_wall_s'] / 60:.1f} "
              f"min, driver merge {p['driver_merge_s'] / 60:.1f} min, {p['bytes_moved_total_gb']:.0f} GB through "
              f"the driver, {p['tasks']} tasks")
    if args.widgets:
        print("\n=== widgets on the finished projects")
        write_results(OUT, result)
        record_widgets(widgets_stage(sizes, args.work), config)
        result = read_results(OUT)
    print("\ngrowth exponents (time ~ N^e):", json.dumps({k: round(v, 2) for k, v in
                                                        result["growth_exponents"].items()}))
    write_results(OUT, result)


if __name__ == "__main__":
    main()
