"""The whole pipeline in one place: ingest -> labels -> register -> stitch -> time-lapse -> time splatting.

Each step is the same swappable options object its own command uses; ``Pipeline.run`` calls them in order on a
project folder. Every step is resumable (features, matches, panoramas and splat checkpoints already in the
project are reused), so re-running after adding photos only does the new work. Every step returns a report
with a ``summary()``, which the pipeline collects. ``run_demo`` first generates the synthetic pocket time-lapse
(the bundled demo data) and then runs the pipeline on it (``ptl run --demo``); ``demo_project`` returns the
finished demo project, building it first when it is not (the notebooks and tests start from it).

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
from typing import TYPE_CHECKING, Protocol

from .catalog import IngestOptions, ingest
from .labels import LabelOptions, WeatherOptions, label_project
from .project import Project
from .registration import RegistrationOptions, register
from .stitch import Stitcher
from .timelapse import TimelapseOptions, make_timelapse

if TYPE_CHECKING:  # torch is imported only when the splat step runs
    from .splat import TrainResult


@dataclass
class SplatStep:
    """Train a small time-splatting model at the end of the pipeline (``None`` in ``Pipeline.splat`` skips it)."""

    size: int = 192
    gaussians: int = 6000
    iterations: int = 300
    device: str = "cpu"

    def __call__(self, project: Project, progress: bool = True) -> SplatStepReport:
        from .extras import require

        require("torch", "the time-splatting step")
        from .splat import TrainOptions, train_project

        opts = TrainOptions(gaussians=self.gaussians, iterations=self.iterations, long_side=self.size,
                            device=self.device)
        return SplatStepReport(train_project(project, opts, progress=progress, project_id=project.identity()))


@dataclass
class SplatStepReport:
    """The training step's result (``ptl_core.splat.TrainResult``) as the pipeline reports it."""

    result: TrainResult

    def summary(self) -> str:
        r = self.result
        return "\n".join([f"skipped: {s}" for s in r.skipped] + [r.summary(), f"wrote {r.model_path}"])


class StepReport(Protocol):
    """What every step returns: something that says what it did."""

    def summary(self) -> str: ...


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

        def step(name: str, fn: Callable[[], StepReport]) -> bool:
            say(f"== {name}")
            t0 = time.perf_counter()
            try:
                text = fn().summary()
            except Exception as exc:
                report.steps.append((name, time.perf_counter() - t0, f"error: {exc}"))
                report.failed = f"{name}: {exc}"
                say(f"error in {name}: {exc}")
                return False
            report.steps.append((name, time.perf_counter() - t0, text))
            if text:
                say(text)
            return True

        steps: list[tuple[str, Callable[[], StepReport]]] = [
            ("ingest", lambda: ingest(images_dir, project_dir, self.ingest, progress=progress)),
            ("labels", lambda: label_project(report.project, self.labels)),
            ("register", lambda: register(report.project, self.registration)),
            ("stitch", lambda: self.stitcher.run(report.project, progress=progress)),
            ("timelapse", lambda: make_timelapse(report.project, report.project.root / self.timelapse_file,
                                                 self.timelapse, progress=progress)),
        ]
        if self.splat is not None:
            steps.append(("splat", lambda: self.splat(report.project, progress=progress)))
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
        for name, fn in steps:
            if not step(name, fn):
                break
        return report


DEMO_RESULTS = ("catalog.parquet", "labels.parquet", "registration.parquet", "panoramas.parquet", "timelapse.mp4")


def demo_photos(demo_dir: str | os.PathLike = "demo", sessions: int | None = None,
                echo: Callable[[str], None] | None = print) -> Path:
    """The synthetic demo photos in ``demo_dir/photos``: generated, or reused when a finished set is there.

    ``sessions=None`` reuses whatever demo is there (else the preset's size); a different number than the one
    there is an error rather than a silent rebuild.
    """
    from . import synthetic

    photos = Path(demo_dir).expanduser() / "photos"
    existing = _demo_sessions(photos)
    if sessions is None and existing is not None:
        sessions = existing  # reuse whatever demo is there (e.g. the notebooks' small one)
    elif sessions is not None and existing is not None and existing != sessions:
        raise ValueError(f"{photos} holds a {existing}-session demo, not {sessions}: pass --sessions {existing}, "
                         "or use another folder")
    if echo:
        echo(f"== synthetic demo data -> {photos}")
    synthetic.generate(photos, "demo", **({"n_sessions": sessions} if sessions else {}))
    return photos


def run_demo(demo_dir: str | os.PathLike = "demo", sessions: int | None = None, pipeline: Pipeline | None = None,
             progress: bool = True, echo: Callable[[str], None] | None = print) -> PipelineReport:
    """Generate the synthetic demo photos into ``demo_dir/photos`` (reused when present) and run the pipeline
    into ``demo_dir/project``, with the demo's own weather file standing in for meteostat."""
    demo_dir = Path(demo_dir).expanduser()
    photos = demo_photos(demo_dir, sessions, echo)
    pipeline = pipeline or Pipeline()
    weather = photos / "weather_hourly.csv.gz"
    if pipeline.labels.weather.weather_file is None and weather.exists():
        pipeline.labels.weather = WeatherOptions(weather_file=weather)
    return pipeline.run(photos / "images", demo_dir / "project", progress=progress, echo=echo)


def demo_project(demo_dir: str | os.PathLike = "demo", sessions: int | None = None, build: bool = True,
                 project_dir: str | os.PathLike | None = None, echo: Callable[[str], None] | None = print,
                 ) -> Project:
    """The finished demo project ``demo_dir/project``, built first when any of :data:`DEMO_RESULTS` is missing.

    The build is :func:`run_demo` without time splatting (each step resumes, so an interrupted build goes on
    where it stopped). ``project_dir`` names a finished project elsewhere (what ``PTL_PROJECT`` points at);
    ``build=False`` raises FileNotFoundError instead of building, unless ``demo_dir/photos`` holds a demo to
    build from.

    Raises
    ------
    RuntimeError
        When the build stops at a step (the message names it).
    """
    demo_dir = Path(demo_dir).expanduser()
    project_dir = Path(project_dir).expanduser() if project_dir else demo_dir / "project"
    say = echo or (lambda _msg: None)
    missing = [name for name in DEMO_RESULTS if not (project_dir / name).is_file()]
    if not missing:
        say(f"using the finished demo project in {project_dir}")
        return Project(project_dir)
    if not build and not (demo_dir / "photos" / "scene.json").is_file():
        raise FileNotFoundError(f"{project_dir}: not a finished demo project (missing {missing}); "
                                "run `ptl run --demo DIR` first")
    t0 = time.perf_counter()
    report = run_demo(demo_dir, sessions=sessions, pipeline=Pipeline(splat=None), progress=False, echo=None)
    say(report.summary())
    if report.failed:
        raise RuntimeError(f"the demo build stopped at {report.failed}")
    say(f"demo built in {time.perf_counter() - t0:.0f} s")
    return report.project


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
