"""Binder: binder/ alone builds an environment that runs the notebooks.

repo2docker ignores the root ``pyproject.toml`` once a ``binder/`` folder exists, so the package's dependencies
and its ``[splat]`` and ``[lab]`` extras are repeated in ``binder/requirements.txt``, with torch from PyTorch's
CPU-only index (Binder has no GPU). These tests check that the lists agree, that the notebooks are the ones the
generator writes (and carry no outputs), and -- the slow one -- that a fresh virtual environment built from
``binder/`` (requirements, then ``postBuild``) runs the quickstart notebook with ``jupyter nbconvert --execute``.
That index cannot be reached from this project's machines, so the slow test swaps its one line, and the torch
requirement, for the torch installed here (the venv sees this interpreter's packages): it then installs only
what is missing instead of writing gigabytes.
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.specifiers import SpecifierSet
from packaging.utils import canonicalize_name

REPO = Path(__file__).resolve().parents[1]
BINDER = REPO / "binder"
NOTEBOOKS = REPO / "notebooks"
# Needed to build and run the notebooks on Binder but not dependencies of the package itself
# (editables: hatchling's editable wheels, needed because postBuild builds without isolation).
BINDER_ONLY = {"hatchling", "hatch-jupyter-builder", "editables", "ipykernel", "nbconvert", "nbval"}
# the package's extras that Binder installs (the notebooks train a model and run in JupyterLab)
BINDER_EXTRAS = ("splat", "lab")
CPU_INDEX = "--extra-index-url https://download.pytorch.org/whl/cpu"


def read_requirements(path: Path) -> dict[str, Requirement]:
    """Requirement lines of a pip requirements file by canonical name (comments and blanks skipped)."""
    out: dict[str, Requirement] = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        if line == CPU_INDEX:
            continue  # where torch comes from, not a requirement
        if line.startswith("-"):
            raise AssertionError(f"{path}:{n}: pip options ({line!r}) would change what every test here installs")
        req = Requirement(line)
        name = canonicalize_name(req.name)
        assert name not in out, f"{path}:{n}: {req.name} is listed twice"
        out[name] = req
    return out


def project_dependencies() -> dict[str, Requirement]:
    """The package's dependencies plus those of the extras Binder installs."""
    meta = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    reqs = [*meta["dependencies"], *(r for extra in BINDER_EXTRAS for r in meta["optional-dependencies"][extra])]
    return {canonicalize_name(r.name): r for r in map(Requirement, reqs)}


def test_binder_takes_torch_from_the_cpu_index():
    lines = [line.strip() for line in (BINDER / "requirements.txt").read_text().splitlines()]
    assert CPU_INDEX in lines, "binder/requirements.txt: Binder has no GPU; take torch from PyTorch's CPU index"
    assert "torch" in read_requirements(BINDER / "requirements.txt")


def local_torch_requirements(text: str, torch_version: str) -> str:
    """binder/requirements.txt with the CPU index line dropped and torch pinned to the installed one."""
    out = []
    for line in text.splitlines():
        bare = line.split("#", 1)[0].strip()
        if bare == CPU_INDEX:
            continue
        if bare and canonicalize_name(Requirement(bare).name) == "torch":
            line = f"torch=={torch_version}"
        out.append(line)
    return "\n".join(out) + "\n"


def test_local_torch_swap_changes_only_the_torch_lines():
    text = (BINDER / "requirements.txt").read_text()
    swapped = local_torch_requirements(text, "2.16.0")
    assert CPU_INDEX not in swapped and "torch==2.16.0" in swapped.splitlines()
    assert len(text.splitlines()) - len(swapped.splitlines()) == 1


def test_binder_requirements_match_the_package_dependencies():
    binder = read_requirements(BINDER / "requirements.txt")
    deps = project_dependencies()
    missing = sorted(set(deps) - set(binder))
    assert not missing, f"binder/requirements.txt lacks package dependencies: {missing}"
    extra = sorted(set(binder) - set(deps) - BINDER_ONLY)
    assert not extra, f"binder/requirements.txt has packages the package does not depend on: {extra}"
    differ = {name: (str(deps[name].specifier), str(binder[name].specifier))
              for name in deps if SpecifierSet(str(deps[name].specifier)) != SpecifierSet(str(binder[name].specifier))}
    assert not differ, f"version specifiers differ (pyproject, binder): {differ}"
    for name in BINDER_ONLY & set(binder):
        assert binder[name].specifier, f"binder/requirements.txt: pin a lower bound for {name}"


def test_build_requirements_cover_pyproject_build_system():
    """postBuild installs with --no-build-isolation, so the build backends must come from requirements.txt."""
    binder = read_requirements(BINDER / "requirements.txt")
    build = tomllib.loads((REPO / "pyproject.toml").read_text())["build-system"]["requires"]
    for req in map(Requirement, build):
        name = canonicalize_name(req.name)
        assert name in binder, f"binder/requirements.txt lacks the build requirement {req}"
        assert SpecifierSet(str(req.specifier)) == binder[name].specifier, (name, req.specifier, binder[name].specifier)


def test_runtime_and_postbuild():
    assert (BINDER / "runtime.txt").read_text().strip() == "python-3.11"
    requires = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["requires-python"]
    assert SpecifierSet(requires).contains("3.11"), f"runtime.txt's python 3.11 does not satisfy {requires}"
    post = BINDER / "postBuild"
    assert os.access(post, os.X_OK), "binder/postBuild must be executable (repo2docker runs it directly)"
    text = post.read_text()
    assert text.startswith("#!/usr/bin/env bash") and "set -euo pipefail" in text
    assert "pip install" in text and "-e ." in text


def test_notebooks_are_generated_and_committed_without_outputs(tmp_path):
    """The .ipynb files are exactly what notebooks/_make_notebooks.py writes, with no outputs."""
    names = sorted(p.name for p in NOTEBOOKS.glob("*.ipynb"))
    assert names[0] == "01_quickstart.ipynb", "the quickstart (what `ptl run --demo --lab` opens) must exist"
    subprocess.run([sys.executable, str(NOTEBOOKS / "_make_notebooks.py"), "--out", str(tmp_path)], check=True)
    assert sorted(p.name for p in tmp_path.glob("*.ipynb")) == names
    for name in names:
        nb = json.loads((NOTEBOOKS / name).read_text())
        assert (tmp_path / name).read_text() == (NOTEBOOKS / name).read_text(), (
            f"notebooks/{name} differs from the generator's output: run python3 notebooks/_make_notebooks.py")
        for cell in nb["cells"]:
            if cell["cell_type"] == "code":
                assert cell["outputs"] == [] and cell["execution_count"] is None, f"{name} has outputs"
        first = "".join(nb["cells"][1]["source"])
        assert "PTL_PROJECT" in first and "PTL_DEMO_DIR" in first, f"{name}: the setup cell reads the env vars"


def _repo_files() -> list[str]:
    """What a clone of this working tree holds: tracked files and untracked files git does not ignore."""
    out = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=REPO, check=True,
                         capture_output=True).stdout.decode()
    return [f for f in out.split("\0") if f and (REPO / f).is_file()]


def _run(cmd: list[str], log: Path, **kw) -> float:
    t0 = time.perf_counter()
    with log.open("a") as fh:
        fh.write(f"$ {' '.join(cmd)}\n")
        fh.flush()
        proc = subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT, **kw)
    if proc.returncode != 0:
        tail = log.read_text()[-4000:]
        raise AssertionError(f"{cmd[:4]} failed with exit status {proc.returncode}; end of {log}:\n{tail}")
    return time.perf_counter() - t0


@pytest.mark.slow
def test_quickstart_runs_in_a_fresh_venv_built_from_binder(tmp_path):
    """python3 -m venv, pip install -r binder/requirements.txt, binder/postBuild, nbconvert --execute."""
    if shutil.which("npm") is None:
        pytest.skip("npm not found: postBuild's editable install builds the widgets with npm (Binder has Node 20)")
    clone = tmp_path / "repo"
    for rel in _repo_files():
        (clone / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / rel, clone / rel)
    assert not (clone / "ptl_widgets" / "static" / "explorer.js").exists(), "built bundles are not in a clone"
    venv = tmp_path / "venv"
    log = tmp_path / "build.log"
    bin_dir = venv / "bin"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env.update(PATH=f"{bin_dir}{os.pathsep}{env.get('PATH', '')}", VIRTUAL_ENV=str(venv),
               PIP_DISABLE_PIP_VERSION_CHECK="1")
    pytest.importorskip("torch", reason="the test takes the installed torch instead of the CPU index's")
    requirements = tmp_path / "requirements-local-torch.txt"
    # the distribution's version (torch.__version__ may carry a local tag such as +cu132 that pip does not see)
    requirements.write_text(local_torch_requirements((clone / "binder" / "requirements.txt").read_text(),
                                                     importlib.metadata.version("torch")))
    timings = {}
    try:
        timings["venv"] = _run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)], log)
        timings["requirements"] = _run([str(bin_dir / "python"), "-m", "pip", "install", "-q", "-r",
                                        str(requirements)], log, env=env, cwd=clone)
        timings["postBuild"] = _run(["bash", str(clone / "binder" / "postBuild")], log, env=env, cwd=clone)
        assert (clone / "ptl_widgets" / "static" / "explorer.js").is_file(), "postBuild did not build the widgets"
        # A fresh HOME: no user kernels or settings leak in; the demo is built small inside the test folder.
        home = tmp_path / "home"
        home.mkdir()
        run_env = dict(env, HOME=str(home), PTL_DEMO_DIR=str(tmp_path / "demo"), PTL_DEMO_SESSIONS="6",
                       MPLBACKEND="Agg", TORCHINDUCTOR_CACHE_DIR=str(tmp_path / "inductor"))
        run_env.pop("PTL_PROJECT", None)
        out_dir = tmp_path / "executed"
        # `python -m nbconvert`: the venv's Python runs it and so the kernel (the venv has no `jupyter`
        # script of its own when jupyter-core comes from the system site packages)
        timings["notebook"] = _run([str(bin_dir / "python"), "-m", "nbconvert", "--to", "notebook", "--execute",
                                    "--ExecutePreprocessor.timeout=1200", "--output-dir", str(out_dir),
                                    str(clone / "notebooks" / "01_quickstart.ipynb")], log, env=run_env,
                                   cwd=clone / "notebooks")
        executed = json.loads((out_dir / "01_quickstart.ipynb").read_text())
        text = "".join(o.get("text", "") if isinstance(o.get("text", ""), str) else "".join(o["text"])
                       for c in executed["cells"] if c["cell_type"] == "code" for o in c["outputs"])
        # The kernel was the venv's Python with the clone's package, not this interpreter's.
        assert f"python: {venv}" in text, text[:2000]
        assert f"ptl_core: {clone}" in text, text[:2000]
        assert (tmp_path / "demo" / "project" / "timelapse.mp4").is_file()
        assert executed["cells"][-1]["cell_type"] in ("code", "markdown")
        errors = [o for c in executed["cells"] if c["cell_type"] == "code" for o in c["outputs"]
                  if o.get("output_type") == "error"]
        assert not errors, errors
    finally:
        print("fresh-venv timings (s):", {k: round(v, 1) for k, v in timings.items()})
        # never leave a venv in pytest's kept temporary folders
        shutil.rmtree(venv, ignore_errors=True)
