"""The core install works without its extras: no torch, no JupyterLab, no Voila.

Subprocesses run with those modules made unimportable (a finder first on ``sys.meta_path`` answers "No module
named ..." as for a module that is not installed; ``sys.modules[name] = None`` would not do: SciPy looks torch
up in ``sys.modules``) and do what a user of the core install does: ingest, labels, register, stitch and
the time-lapse of a tiny synthetic project through the CLI, then every widget on it (the scrubber on an exported
model), checking at the end that torch was never imported. Commands that need an extra must name it. Also:
``ptl --help`` imports none of the heavy modules, and the numpy renderer of exports equals the torch one.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
BLOCKED = ("torch", "jupyterlab", "voila")
HEAVY = ("cv2", "pandas", "scipy", "torch", "pycolmap", "skimage", "pvlib", "meteostat", "pyarrow")

# What runs first in every subprocess: the extras are "not installed".
PRELUDE = textwrap.dedent(f"""\
    import sys

    class _NotInstalled:
        def find_spec(self, name, path=None, target=None):
            if name.partition(".")[0] in {BLOCKED!r}:
                raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
            return None

    sys.meta_path.insert(0, _NotInstalled())
    """)

# Ingest .. time-lapse through the CLI, then `ptl run` again (resumes: nothing new) with its splat step on.
PIPELINE = textwrap.dedent("""\
    import contextlib, io, json, sys
    from ptl_core import synthetic
    from ptl_core.cli import main
    photos, project = sys.argv[1], sys.argv[2]
    synthetic.generate(photos, "demo", n_sessions=4, width=320, height=240, night_fraction=0.0, seed=3,
                       secondaries=(1, 2))
    images, weather = f"{photos}/images", f"{photos}/weather_hourly.csv.gz"
    codes = {}
    for argv in (["ingest", images, project, "--quiet"], ["labels", project, "--weather-file", weather],
                 ["register", project, "--max-image-size", "320"], ["stitch", project],
                 ["timelapse", project, "--out", f"{project}/timelapse.mp4"]):
        codes[argv[0]] = main(argv)
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        codes["run"] = main(["run", images, project, "--quiet", "--weather-file", weather, "--max-image-size", "320"])
        codes["splat train"] = main(["splat", "train", project])
        codes["run --lab"] = main(["run", images, project, "--quiet", "--no-splat", "--lab"])
        codes["app"] = main(["app", project, "--no-browser"])
    try:
        from ptl_core.splat import fit  # noqa: F401
        api = "imported"
    except ModuleNotFoundError as exc:
        api = str(exc)
    print(json.dumps({"codes": codes, "stderr": err.getvalue(), "api": api,
                      "loaded": sorted(m for m in ("torch", "jupyterlab", "voila") if m in sys.modules)}))
    """)

WIDGETS = textwrap.dedent("""\
    import json, sys
    import ptl_widgets
    from ptl_core.project import Project
    project = Project(sys.argv[1])
    made = {}
    for name in ptl_widgets.__all__:
        cls = getattr(ptl_widgets, name)
        kwargs = {"long_side": 64} if name == "SplatScrubber" else {}
        widget = cls(project, **kwargs)
        made[name] = type(widget).__name__
    scrubber = ptl_widgets.SplatScrubber(project, long_side=64)
    frame = scrubber.render_srgb()
    print(json.dumps({"made": made, "frame": list(frame.shape), "has_export": scrubber.export is not None,
                      "torch": "torch" in sys.modules}))
    """)


def _python(code: str, *args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    env_code = PRELUDE + code
    proc = subprocess.run([sys.executable, "-c", env_code, *args], capture_output=True, text=True, cwd=REPO,
                          timeout=timeout)
    assert proc.returncode == 0, f"exit {proc.returncode}\n--- stdout\n{proc.stdout[-3000:]}\n--- stderr\n" \
                                 f"{proc.stderr[-5000:]}"
    return proc


def _last_json(text: str) -> dict:
    return json.loads(text.strip().splitlines()[-1])


def test_help_and_version_import_no_heavy_module():
    code = textwrap.dedent(f"""\
        import sys, contextlib, io
        from ptl_core.cli import build_parser, main
        build_parser(steps=[])
        with contextlib.redirect_stdout(io.StringIO()) as out:
            for argv in (["--help"], ["--version"]):
                try:
                    main(argv)
                except SystemExit:
                    pass
        print(out.getvalue().splitlines()[-1])
        print(",".join(m for m in {HEAVY!r} if m in sys.modules))
        """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, check=True)
    version_line, loaded = proc.stdout.splitlines()[-2:]
    assert loaded == "", f"building the parser imported {loaded}"
    from ptl_core import __version__

    assert version_line == f"ptl {__version__}"


def test_every_step_is_listed_and_configures():
    """Lazy configuration must not lose a step: each one still builds its flags and parses --help."""
    from ptl_core.cli import COMMANDS, build_parser

    parser = build_parser()
    for name in COMMANDS:
        with pytest.raises(SystemExit) as exc:
            parser.parse_args([name, "--help"])
        assert exc.value.code == 0, name


def test_one_version():
    """The version is written once (ptl_core.__version__); pyproject and package.json do not repeat it."""
    meta = tomllib.loads((REPO / "pyproject.toml").read_text())
    assert "version" not in meta["project"] and "version" in meta["project"]["dynamic"]
    assert meta["tool"]["hatch"]["version"]["path"] == "ptl_core/__init__.py"
    assert "version" not in json.loads((REPO / "package.json").read_text())


def test_extras_split():
    """torch, JupyterLab and Voila are extras; `all` holds every other runtime extra; `test` pulls `lab`."""
    from packaging.requirements import Requirement

    meta = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    core = {Requirement(r).name for r in meta["dependencies"]}
    assert not core & {"torch", "jupyterlab", "voila"}, core
    extras = meta["optional-dependencies"]
    assert {Requirement(r).name for r in extras["splat"]} == {"torch"}
    assert {Requirement(r).name for r in extras["lab"]} == {"jupyterlab", "voila"}
    assert Requirement(extras["all"][0]).extras == {"splat", "lab", "distributed"}
    assert any(Requirement(r).name == "pocket-timelapse" and "lab" in Requirement(r).extras for r in extras["test"])


@pytest.mark.slow
def test_core_workflow_without_torch_jupyterlab_or_voila(tmp_path):
    photos, project = tmp_path / "photos", tmp_path / "project"
    out = _last_json(_python(PIPELINE, str(photos), str(project)).stdout)
    codes = out["codes"]
    for step in ("ingest", "labels", "register", "stitch", "timelapse", "run"):
        assert codes[step] == 0, (step, out)
    assert (project / "timelapse.mp4").stat().st_size > 0
    assert codes["splat train"] == 1 and codes["run --lab"] == 1 and codes["app"] == 1, out
    stderr = out["stderr"]
    assert "time splatting is skipped" in stderr and "pocket-timelapse[splat]" in stderr, stderr
    assert "ptl splat train needs PyTorch" in stderr, stderr
    assert "--lab needs JupyterLab" in stderr and "pocket-timelapse[lab]" in stderr, stderr
    assert "ptl app needs Voila" in stderr, stderr
    assert "needs PyTorch" in out["api"] and "pocket-timelapse[splat]" in out["api"], out["api"]
    assert out["loaded"] == [], out

    # An exported model for the scrubber: written here, where torch may be installed (reading needs none).
    torch = pytest.importorskip("torch", reason="writing an export needs torch; the core workflow passed")
    from ptl_core.splat.export import write_export
    from tests.test_widgets_scrubber import random_model

    h, w = 48, 64
    with torch.no_grad():
        write_export(random_model(n_refl=30, n_shade=20, height=h, width=w), project / "splat" / "export")
    shown = _last_json(_python(WIDGETS, str(project)).stdout)
    assert set(shown["made"]) == {"SampleExplorer", "LabelTool", "AlignmentGraphView", "SplatScrubber", "App"}
    assert shown["has_export"] and shown["frame"][-1] == 3, shown
    assert shown["torch"] is False, "a widget imported torch"


def test_numpy_export_renderer_equals_rasterize_windows():
    """The torch-free renderer of exports gives rasterize_windows's image (every window size, edges, cut)."""
    torch = pytest.importorskip("torch")
    from ptl_core.splat.export import rasterize_windows_numpy
    from ptl_core.splat.raster import rasterize_windows

    rng = np.random.default_rng(0)
    n, h, w = 400, 70, 90
    means = np.column_stack([rng.uniform(-30, w + 30, n), rng.uniform(-30, h + 30, n)])
    sigma = np.exp(rng.uniform(np.log(0.3), np.log(60.0), (n, 2)))  # windows from 2 px to the 128 px cap
    ang = rng.uniform(0, np.pi, n)
    cos, sin = np.cos(ang), np.sin(ang)
    inv1, inv2 = 1 / sigma[:, 0] ** 2, 1 / sigma[:, 1] ** 2
    conic = np.column_stack([cos * cos * inv1 + sin * sin * inv2, cos * sin * (inv1 - inv2),
                             sin * sin * inv1 + cos * cos * inv2])
    radius = 3 * sigma.max(1)
    amps = rng.normal(size=(n, 3))
    ref = rasterize_windows(*(torch.from_numpy(a) for a in (means, conic, amps, radius)), h, w).numpy()
    got = rasterize_windows_numpy(means, conic, amps, radius, h, w)
    assert got.shape == (3, h, w)
    np.testing.assert_allclose(got, ref, atol=1e-9)
    assert np.abs(ref).max() > 1  # the image is not empty
