"""The whole pipeline in one place: ingest -> labels -> register -> stitch -> time-lapse -> time splatting.

Each step is the same swappable options object its own command uses; ``Pipeline.run`` calls them in order on a
project folder. Every step is resumable (features, matches, panoramas and splat checkpoints already in the
project are reused), so re-running after adding photos only does the new work. ``run_demo`` first generates the
synthetic pocket time-lapse (the bundled demo data) and then runs the pipeline on it.

Examples
--------
>>> from ptl_core.pipeline import Pipeline
>>> report = Pipeline().run("~/photos/balcony", "~/balcony.ptl")     # doctest: +SKIP
>>> print(report.summary())                                          # doctest: +SKIP
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from .catalog import IngestOptions, ingest
from .labels import LabelOptions, WeatherOptions, label_project
from .project import Project
from .register import RegistrationOptions, register
from .stitch import Stitcher
from .timelapse import TimelapseOptions, make_timelapse


@dataclass
class SplatStep:
    """Train a small time-splatting model at the end of the pipeline (``None`` in ``Pipeline.splat`` skips it)."""

    size: int = 192
    gaussians: int = 6000
    iterations: int = 400
    device: str = "cpu"

    def __call__(self, project: Project, progress: bool = True) -> str:
        from .splat.train import TrainOptions, train_project

        opts = TrainOptions(gaussians=self.gaussians, iterations=self.iterations, long_side=self.size,
                            device=self.device)
        result = train_project(project, opts, progress=progress, project_id=project.identity())
        lines = [f"skipped: {s}" for s in result["skipped"]] + [result["summary"], f"wrote {result['model_path']}"]
        return "\n".join(lines)


@dataclass
class PipelineReport:
    """What each step said, how long it took, and where the results are."""

    project: Project
    steps: list[tuple[str, float, str]] = field(default_factory=list)
    outputs: dict[str, Path] = field(default_factory=dict)
    failed: str | None = None

    def summary(self) -> str:
        lines = []
        for name, seconds, text in self.steps:
            lines.append(f"[{name}] {seconds:.1f} s")
            lines += [f"  {line}" for line in text.strip().splitlines() if line.strip()]
        if self.failed:
            lines.append(f"stopped at: {self.failed}")
        lines.append("results:")
        lines += [f"  {k:<13} {v}" for k, v in self.outputs.items() if Path(v).exists()]
        return "\n".join(lines)


@dataclass
class Pipeline:
    """Every step's options; change one, keep the rest.

    Attributes
    ----------
    ingest, labels, registration, stitcher, timelapse :
        The options of ``ptl ingest``, ``ptl labels``, ``ptl register``, ``ptl stitch`` and ``ptl timelapse``.
    timelapse_file : str
        File name of the time-lapse video, inside the project folder.
    splat : SplatStep or None
        Time splatting at the end; None skips it.
    """

    ingest: IngestOptions = field(default_factory=IngestOptions)
    labels: LabelOptions = field(default_factory=LabelOptions)
    registration: RegistrationOptions = field(default_factory=RegistrationOptions)
    stitcher: Stitcher = field(default_factory=Stitcher)
    timelapse: TimelapseOptions = field(default_factory=lambda: TimelapseOptions(smooth=0.0, caption="%Y-%m-%d %H:%M"))
    timelapse_file: str = "timelapse.mp4"
    splat: SplatStep | None = field(default_factory=SplatStep)

    def run(self, images_dir: str | os.PathLike, project_dir: str | os.PathLike, progress: bool = True,
            echo: Callable[[str], None] | None = print) -> PipelineReport:
        """Run every step on ``images_dir`` into ``project_dir``; stops at the first step that fails."""
        project_dir = Path(project_dir).expanduser()
        say = echo or (lambda _msg: None)
        report = PipelineReport(project=Project(project_dir))

        def step(name: str, fn: Callable[[], str]) -> bool:
            say(f"== {name}")
            t0 = time.perf_counter()
            try:
                text = fn() or ""
            except Exception as exc:
                report.steps.append((name, time.perf_counter() - t0, f"error: {exc}"))
                report.failed = f"{name}: {exc}"
                say(f"error in {name}: {exc}")
                return False
            report.steps.append((name, time.perf_counter() - t0, text))
            if text:
                say(text)
            return True

        def do_ingest() -> str:
            rep = ingest(images_dir, project_dir, self.ingest, progress=progress)
            lines = [f"warning: {w}" for w in rep.warnings[:20]] + [f"skipped: {s}" for s in rep.skipped]
            if len(rep.warnings) > 20:
                lines.append(f"... and {len(rep.warnings) - 20} more warnings")
            return "\n".join(lines + [rep.summary()])

        def do_labels() -> str:
            labels, notes = label_project(report.project, self.labels)
            return "\n".join(notes + [f"labels for {len(labels)} images; cloud cover for "
                                      f"{int(labels['cloud_cover'].notna().sum())}"])

        def do_register() -> str:
            return register(report.project, self.registration).summary()

        def do_stitch() -> str:
            rep = self.stitcher.run(report.project, progress=progress)
            return rep.summary() if hasattr(rep, "summary") else str(rep)

        def do_timelapse() -> str:
            out = report.project.root / self.timelapse_file
            rep = make_timelapse(report.project, out, self.timelapse, progress=progress)
            return rep.summary()

        report.outputs = {
            "catalog": report.project.path("catalog"),
            "labels": report.project.path("labels"),
            "colmap db": report.project.colmap_db,
            "registration": report.project.path("registration"),
            "graph": report.project.graph_dir,
            "panoramas": report.project.panoramas_dir,
            "time-lapse": report.project.root / self.timelapse_file,
            "splat model": report.project.splat_dir,
        }
        ok = step("ingest", do_ingest) and step("labels", do_labels) and step("register", do_register) \
            and step("stitch", do_stitch) and step("timelapse", do_timelapse)
        if ok and self.splat is not None:
            step("splat", lambda: self.splat(report.project, progress=progress))
        return report


def run_demo(demo_dir: str | os.PathLike = "demo", sessions: int | None = None, pipeline: Pipeline | None = None,
             progress: bool = True, echo: Callable[[str], None] | None = print) -> PipelineReport:
    """Generate the synthetic demo photos into ``demo_dir/photos`` (reused when present) and run the pipeline
    into ``demo_dir/project``, with the demo's own weather file standing in for meteostat."""
    from . import synthetic

    demo_dir = Path(demo_dir).expanduser()
    photos = demo_dir / "photos"
    existing = _demo_sessions(photos)
    if sessions is None and existing is not None:
        sessions = existing  # reuse whatever demo is there (e.g. the notebooks' small one)
    elif sessions is not None and existing is not None and existing != sessions:
        raise ValueError(f"{photos} holds a {existing}-session demo, not {sessions}: pass --sessions {existing}, "
                         "or use another folder")
    overrides = {"n_sessions": sessions} if sessions else {}
    if echo:
        echo(f"== synthetic demo data -> {photos}")
    synthetic.generate(photos, "demo", **overrides)
    pipeline = pipeline or Pipeline()
    weather = demo_dir / "photos" / "weather_hourly.csv.gz"
    if pipeline.labels.weather.weather_file is None and weather.exists():
        pipeline.labels.weather = WeatherOptions(weather_file=weather)
    return pipeline.run(photos / "images", demo_dir / "project", progress=progress, echo=echo)


def _demo_sessions(photos: Path) -> int | None:
    """Sessions of a finished demo data set in ``photos``, or None when there is none."""
    import json

    scene = photos / "scene.json"
    try:
        meta = json.loads(scene.read_text())
    except (OSError, ValueError):
        return None
    if not meta.get("complete"):
        return None
    return int(meta.get("config", {}).get("n_sessions", meta.get("n_sessions")))
