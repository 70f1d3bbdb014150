"""Packaging: the sdist and the wheel hold what a user needs, a wheel builds from the sdist without node, and
the wheel works from a fresh virtual environment.

``python -m build`` makes the sdist and, from it, the wheel. Their listings must hold every widget bundle
(every ``js/<name>.ts`` as ``ptl_widgets/static/<name>.js``, plus ``widgets.css``), the notebooks, the licence
and ``py.typed``. The sdist, unpacked, builds a wheel with no node on PATH (hatch-jupyter-builder skips npm when
every bundle is there) and refuses to when a bundle is missing. The wheel, installed with ``--no-deps`` into a
fresh virtual environment that sees this interpreter's packages (``--system-site-packages``: torch and the
others are not downloaded again), runs ``ptl --version`` and ``ptl notebooks``, imports every widget from
itself (not from this checkout), runs the core workflow with torch, JupyterLab and Voila unimportable, and
renders a widget in a real JupyterLab + Chromium whose kernel is that environment's Python.

These take a minute or two (the build's isolated environments, a venv, a pipeline, a lab): marked
``packaging`` and ``slow``; ``bash scripts/test`` runs them.
"""

from __future__ import annotations

import email
import json
import os
import shutil
import subprocess
import sys
import tarfile
import time
import tomllib
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
STATIC = "ptl_widgets/static"


def bundles() -> list[str]:
    """Every file js/build.mjs writes into ptl_widgets/static (relative to the repository)."""
    names = sorted(p.stem for p in (REPO / "js").glob("*.ts") if not p.name.endswith(".d.ts"))
    return [f"{STATIC}/{n}.js" for n in names] + [f"{STATIC}/widgets.css"]


def notebooks() -> list[str]:
    return sorted(p.name for p in (REPO / "notebooks").glob("*.ipynb"))


def test_hatch_lists_every_bundle():
    """ensured-targets / skip-if-exists name every bundle: a tree holding only some must not pass as built."""
    hook = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["hatch"]["build"]["hooks"]["jupyter-builder"]
    assert sorted(hook["ensured-targets"]) == sorted(bundles())
    assert sorted(hook["skip-if-exists"]) == sorted(bundles())
    targets = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["hatch"]["build"]["targets"]
    for target in ("wheel", "sdist"):
        assert sorted(targets[target]["artifacts"]) == [f"{STATIC}/*.css", f"{STATIC}/*.js"], target
    shipped = targets["wheel"]["force-include"]
    assert sorted(shipped) == [f"notebooks/{n}" for n in notebooks()]
    assert all(dest == f"ptl_core/{src}" for src, dest in shipped.items())


def test_missing_bundle_message_speaks_to_wheel_users():
    from ptl_widgets._util import missing_bundle_message

    text = missing_bundle_message(REPO / STATIC / "x.js")
    assert "repository root" not in text and "Reinstall pocket-timelapse" in text


# ---------------------------------------------------------------------------------------------------------
# the archives

def _run(cmd: list, log: Path, timeout: float = 900, **kw) -> subprocess.CompletedProcess:
    with log.open("a") as fh:
        fh.write(f"$ {' '.join(map(str, cmd))}\n")
        fh.flush()
        proc = subprocess.run(list(map(str, cmd)), stdout=fh, stderr=subprocess.STDOUT, timeout=timeout, **kw)
    return proc


def _check(proc: subprocess.CompletedProcess, log: Path) -> None:
    assert proc.returncode == 0, f"{proc.args[:5]} exited {proc.returncode}; end of {log}:\n{log.read_text()[-4000:]}"


def _clean_env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    env.update(PIP_DISABLE_PIP_VERSION_CHECK="1", **extra)
    return env


def _ensure_build(log: Path) -> None:
    try:
        import build  # noqa: F401
    except ImportError:  # the test extra lists it; a bare environment gets it from the package index
        _check(_run([sys.executable, "-m", "pip", "install", "-q", "build"], log), log)


@pytest.fixture(scope="module")
def dist(tmp_path_factory) -> dict[str, Path]:
    """``python -m build`` of this checkout: the sdist, and the wheel built from it."""
    missing = [b for b in bundles() if not (REPO / b).is_file()]
    if missing:
        pytest.fail(f"bundles not built ({missing}): run `npm ci && npm run build` first (.ci/run does)")
    out = tmp_path_factory.mktemp("dist")
    log = out / "build.log"
    _ensure_build(log)
    _check(_run([sys.executable, "-m", "build", "--outdir", out / "archives", REPO], log, env=_clean_env()), log)
    sdists = list((out / "archives").glob("*.tar.gz"))
    wheels = list((out / "archives").glob("*.whl"))
    assert len(sdists) == 1 and len(wheels) == 1, list((out / "archives").iterdir())
    return {"sdist": sdists[0], "wheel": wheels[0], "dir": out, "log": log}


def _wheel_names(wheel: Path) -> set[str]:
    with zipfile.ZipFile(wheel) as z:
        return set(z.namelist())


def _check_wheel(wheel: Path) -> None:
    from ptl_core import __version__

    names = _wheel_names(wheel)
    for rel in bundles():
        assert rel in names, f"{wheel.name} lacks {rel}"
    for nb in notebooks():
        assert f"ptl_core/notebooks/{nb}" in names, f"{wheel.name} lacks the notebook {nb}"
    assert {"ptl_core/py.typed", "ptl_widgets/py.typed"} <= names
    info = f"pocket_timelapse-{__version__}.dist-info"
    assert f"{info}/licenses/LICENSE" in names
    with zipfile.ZipFile(wheel) as z:
        meta = email.message_from_bytes(z.read(f"{info}/METADATA"))
    assert meta["Version"] == __version__
    assert meta["License-Expression"] == "BSD-3-Clause"
    requires = [r.replace("'", '"') for r in meta.get_all("Requires-Dist")]
    core = [r for r in requires if "extra ==" not in r]
    for heavy in ("torch", "jupyterlab", "voila"):
        assert not [r for r in core if r.startswith(heavy)], f"{heavy} is a core dependency: {core}"
    assert any(r.startswith("torch") and 'extra == "splat"' in r for r in requires), requires
    assert any(r.startswith("jupyterlab") and 'extra == "lab"' in r for r in requires), requires
    assert {"splat", "lab", "distributed", "all", "test"} <= set(meta.get_all("Provides-Extra"))
    assert meta.get_all("Classifier")


@pytest.mark.packaging
@pytest.mark.slow
def test_sdist_and_wheel_contents(dist):
    with tarfile.open(dist["sdist"]) as tar:
        root = tar.getnames()[0].split("/")[0]
        names = {n.removeprefix(root + "/") for n in tar.getnames()}
    for rel in [*bundles(), "LICENSE", "pyproject.toml", "ptl_core/py.typed", "ptl_widgets/py.typed", "js/build.mjs",
                *(f"notebooks/{n}" for n in notebooks())]:
        assert rel in names, f"{dist['sdist'].name} lacks {rel}"
    assert not [n for n in names if n.startswith("node_modules/")]
    _check_wheel(dist["wheel"])


def _no_node_path(base: Path) -> str:
    """A PATH holding only this Python: no node, npm or npx."""
    bin_dir = base / "bin"
    bin_dir.mkdir()
    for name in ("python", "python3"):
        (bin_dir / name).symlink_to(sys.executable)
    path = str(bin_dir)
    assert all(shutil.which(tool, path=path) is None for tool in ("node", "npm", "npx"))
    return path


@pytest.mark.packaging
@pytest.mark.slow
def test_wheel_builds_from_the_sdist_without_node(dist, tmp_path):
    with tarfile.open(dist["sdist"]) as tar:
        tar.extractall(tmp_path / "src", filter="data")
    src = next((tmp_path / "src").iterdir())
    log = tmp_path / "build.log"
    env = _clean_env(PATH=_no_node_path(tmp_path))
    _check(_run([sys.executable, "-m", "build", "--wheel", "--outdir", tmp_path / "wheel", src], log, env=env), log)
    wheel = next((tmp_path / "wheel").glob("*.whl"))
    _check_wheel(wheel)
    # with one bundle gone the build must fail (it would need npm), not ship a wheel without that widget
    (src / STATIC / "scrubber.js").unlink()
    proc = _run([sys.executable, "-m", "build", "--wheel", "--outdir", tmp_path / "wheel2", src], log, env=env)
    assert proc.returncode != 0, "a tree lacking scrubber.js built a wheel without node"
    assert not list((tmp_path / "wheel2").glob("*.whl")) if (tmp_path / "wheel2").exists() else True


# ---------------------------------------------------------------------------------------------------------
# the wheel in a fresh virtual environment

@pytest.fixture(scope="module")
def venv(dist, tmp_path_factory) -> Path:
    """A fresh venv seeing this interpreter's packages, with the wheel installed (--no-deps)."""
    base = tmp_path_factory.mktemp("venv")
    v, log = base / "v", base / "install.log"
    _check(_run([sys.executable, "-m", "venv", "--system-site-packages", v], log), log)
    _check(_run([v / "bin" / "python", "-m", "pip", "install", "-q", "--no-deps", dist["wheel"]], log,
                env=_clean_env()), log)
    return v


def _in_venv(v: Path, args: list, cwd: Path, timeout: float = 600, **env) -> subprocess.CompletedProcess:
    """Run in the venv from a folder outside the checkout (so the checkout is not on sys.path)."""
    run_env = _clean_env(PATH=f"{v / 'bin'}{os.pathsep}{os.environ.get('PATH', '')}", VIRTUAL_ENV=str(v), **env)
    proc = subprocess.run(list(map(str, args)), capture_output=True, text=True, cwd=cwd, env=run_env,
                          timeout=timeout)
    assert proc.returncode == 0, f"{args[:3]} exited {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"
    return proc


@pytest.mark.packaging
@pytest.mark.slow
def test_installed_wheel_runs_version_notebooks_and_imports_every_widget(venv, tmp_path):
    from ptl_core import __version__

    assert _in_venv(venv, [venv / "bin" / "ptl", "--version"], tmp_path).stdout.strip() == f"ptl {__version__}"
    out = _in_venv(venv, [venv / "bin" / "ptl", "notebooks", tmp_path / "nbs"], tmp_path).stdout
    assert sorted(p.name for p in (tmp_path / "nbs").glob("*.ipynb")) == notebooks(), out
    code = ("import json, ptl_core, ptl_widgets, importlib.metadata as md\n"
            "from ptl_core.commands.notebooks import notebooks_dir\n"
            "widgets = {n: getattr(ptl_widgets, n).__module__ for n in ptl_widgets.__all__}\n"
            "print(json.dumps({'core': ptl_core.__file__, 'widgets': ptl_widgets.__file__, 'nb': str(notebooks_dir()),"
            " 'classes': widgets, 'version': md.version('pocket-timelapse')}))")
    got = json.loads(_in_venv(venv, [venv / "bin" / "python", "-c", code], tmp_path).stdout.splitlines()[-1])
    for key in ("core", "widgets", "nb"):
        assert got[key].startswith(str(venv)), f"{key} comes from {got[key]}, not the installed wheel"
    assert set(got["classes"]) == {"SampleExplorer", "LabelTool", "AlignmentGraphView", "SplatScrubber", "App"}
    assert got["version"] == __version__


@pytest.mark.packaging
@pytest.mark.slow
def test_installed_wheel_runs_the_core_workflow_without_extras(venv, tmp_path):
    """ingest .. time-lapse and `ptl run` from the wheel with torch, JupyterLab and Voila unimportable."""
    from tests.test_install import PIPELINE, PRELUDE

    proc = _in_venv(venv, [venv / "bin" / "python", "-c", PRELUDE + PIPELINE, tmp_path / "photos",
                           tmp_path / "project"], tmp_path)
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    steps = ("ingest", "labels", "register", "stitch", "timelapse", "run")
    assert {k: out["codes"][k] for k in steps} == dict.fromkeys(steps, 0), out
    assert "pocket-timelapse[splat]" in out["stderr"] and out["loaded"] == []
    assert (tmp_path / "project" / "timelapse.mp4").stat().st_size > 0

    # `ptl run ... --lab` from the wheel opens copies of the shipped notebooks with this venv's JupyterLab
    # (the server itself is not started: subprocess.call records the command)
    code = ("import json, subprocess, sys\n"
            "calls = []\n"
            "subprocess.call = lambda cmd, **kw: calls.append(cmd) or 0\n"
            "from ptl_core.cli import main\n"
            "rc = main(['run', sys.argv[1], sys.argv[2], '--quiet', '--no-splat', '--lab',"
            " '--weather-file', sys.argv[3], '--max-image-size', '320'])\n"
            "print(json.dumps({'rc': rc, 'calls': calls}))")
    proc = _in_venv(venv, [venv / "bin" / "python", "-c", code, tmp_path / "photos" / "images", tmp_path / "project",
                           tmp_path / "photos" / "weather_hourly.csv.gz"], tmp_path)
    lab = json.loads(proc.stdout.strip().splitlines()[-1])
    opened = [c for c in lab["calls"] if "jupyterlab" in c]  # (imageio-ffmpeg calls ffmpeg -version too)
    assert lab["rc"] == 0 and len(opened) == 1, lab
    cmd = opened[0]
    assert cmd[:3] == [str(venv / "bin" / "python"), "-m", "jupyterlab"], cmd
    assert cmd[3] == str(tmp_path / "notebooks" / notebooks()[0]), cmd
    assert sorted(p.name for p in (tmp_path / "notebooks").glob("*.ipynb")) == notebooks()


@pytest.mark.packaging
@pytest.mark.slow
@pytest.mark.browser
def test_installed_wheel_renders_a_widget_in_jupyterlab(venv, tmp_path):
    """JupyterLab started from the venv (its kernel is the venv's Python): the graph view draws from the wheel."""
    sys.path.insert(0, str(REPO / "tests" / "browser"))
    import harness

    harness.require_browser_stack()

    from tests.test_widgets_graph import make_graph_project

    (tmp_path / "data").mkdir()
    project = make_graph_project(tmp_path / "data")
    home, root, runtime = tmp_path / "home", tmp_path / "notebooks", tmp_path / "runtime"
    settings = home / ".jupyter" / "lab" / "user-settings"
    for d in (home, root, runtime, settings):
        d.mkdir(parents=True, exist_ok=True)
    harness._write_json(settings / "@jupyterlab" / "apputils-extension" / "notification.jupyterlab-settings",
                        {"fetchNews": "false", "checkForUpdates": False})
    port, token = harness.free_port(), os.urandom(16).hex()
    env = _clean_env(PATH=f"{venv / 'bin'}{os.pathsep}{os.environ.get('PATH', '')}", VIRTUAL_ENV=str(venv),
                     HOME=str(home), JUPYTERLAB_SETTINGS_DIR=str(settings), JUPYTER_RUNTIME_DIR=str(runtime),
                     JUPYTER_CONFIG_DIR=str(home / ".jupyter"), IPYTHONDIR=str(home / ".ipython"),
                     JUPYTERLAB_WORKSPACES_DIR=str(home / "workspaces"), ANYWIDGET_HMR="0",
                     # the lab extensions (ipywidgets, anywidget) live under this interpreter's prefix, which
                     # a venv's Jupyter does not search even with --system-site-packages
                     JUPYTER_PATH=str(Path(sys.prefix) / "share" / "jupyter"))
    log = tmp_path / "lab.log"
    # `-m jupyterlab`, not `-m jupyter lab`: the latter execs the first jupyter-lab on PATH (this interpreter's)
    cmd = [str(venv / "bin" / "python"), "-m", "jupyterlab", "--no-browser", "--allow-root",
           "--ServerApp.ip=127.0.0.1", f"--ServerApp.port={port}", "--ServerApp.port_retries=0",
           f"--IdentityProvider.token={token}", f"--ServerApp.root_dir={root}", "--LabApp.expose_app_in_browser=True",
           "--ServerApp.disable_check_xsrf=True", "--LabApp.news_url=",
           "--LabApp.check_for_updates_class=jupyterlab.NeverCheckForUpdate"]
    proc = subprocess.Popen(cmd, env=env, cwd=root, stdout=open(log, "wb"), stderr=subprocess.STDOUT)
    server = harness.LabServer(f"http://127.0.0.1:{port}", token, root, home, runtime, proc, log)
    try:
        deadline = time.time() + 60
        while True:
            assert proc.poll() is None, f"JupyterLab exited: {log.read_text()[-3000:]}"
            try:
                server.api("/api/status")
                break
            except OSError:
                assert time.time() < deadline, f"JupyterLab did not answer: {log.read_text()[-3000:]}"
                time.sleep(0.25)
        # in a child process: the browser tests' session may hold Playwright's sync loop open in this one
        check = tmp_path / "check_in_browser.py"
        check.write_text(_BROWSER_CHECK)
        args = [server.url, token, str(root), str(home), str(runtime), str(project.root), str(venv), str(tmp_path)]
        res = subprocess.run([sys.executable, str(check), *args], capture_output=True, text=True, timeout=300,
                             cwd=REPO)
        assert res.returncode == 0, f"browser check failed:\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
    finally:
        harness.stop_lab(server)


_BROWSER_CHECK = """
import sys
from pathlib import Path

sys.path.insert(0, str(Path.cwd() / "tests" / "browser"))
import harness
from playwright.sync_api import sync_playwright

url, token, root, home, runtime, project, venv, tmp = sys.argv[1:]
server = harness.LabServer(url, token, Path(root), Path(home), Path(runtime), None, Path(tmp) / "lab.log")
with sync_playwright() as p:
    ctx = p.chromium.launch_persistent_context(
        str(Path(tmp) / "chromium"), executable_path=str(harness.CHROMIUM), headless=True,
        args=harness.CHROMIUM_ARGS, viewport={"width": 1200, "height": 900})
    session = harness.LabSession(server, ctx, Path(tmp))
    try:
        nb = session.show([
            "import sys, ptl_widgets\\nfrom ptl_widgets.graphview import AlignmentGraphView",
            f"view = AlignmentGraphView({project!r}, node_size=14)\\nview",
        ], wait_for=".ptl-graph canvas[data-frames]")
        assert nb.wait_for("view.render_ms > 0", timeout_s=30)
        assert "8 images" in nb.page.inner_text(".ptl-graph")
        assert nb.eval("ptl_widgets.__file__").startswith(venv), nb.eval("ptl_widgets.__file__")
        assert nb.eval("sys.executable").startswith(venv), nb.eval("sys.executable")
    finally:
        session.close()
        ctx.close()
print("rendered from", venv)
"""
