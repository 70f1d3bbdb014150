"""Serve the exploration app (ptl_widgets.App: explorer, label tool, graph view and scrubber linked by one
selection) as a standalone web page, with Voila.

`ptl app PROJECT_DIR` starts a Voila server on 127.0.0.1 (--ip to listen elsewhere, at your own risk) and opens
the page in a browser (--no-browser: only print its address). The project folder comes from this command line
only: the page runs a generated notebook whose one cell opens the folder named in the environment of the server
(PTL_APP_PROJECT). Voila runs no code sent by the browser; the page's filter box takes the filter language of
`ptl timelapse --where` (ptl_core.filters.select), never code. Tags added in the page are saved at once to
PROJECT/user_labels.parquet. Stop the server with Ctrl+C.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

ENV_PROJECT = "PTL_APP_PROJECT"
DEFAULT_PORT = 8866

# The notebook Voila serves: no input of its own, the project from the server's environment.
APP_CELL = f"""import os
from ptl_widgets import App

App(os.environ[{ENV_PROJECT!r}])"""


def app_notebook() -> dict:
    """The one-cell notebook (nbformat 4, as JSON) that shows the App on the project named by PTL_APP_PROJECT."""
    return {
        "cells": [{"cell_type": "code", "execution_count": None, "id": "ptl-app", "metadata": {},
                   "outputs": [], "source": APP_CELL}],
        "metadata": {"kernelspec": {"display_name": "Python 3", "language": "python", "name": "python3"},
                     "language_info": {"name": "python"}},
        "nbformat": 4, "nbformat_minor": 5,
    }


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("project_dir", metavar="PROJECT_DIR", help="project folder (after `ptl ingest` at least)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help="port to serve on (default %(default)s)")
    p.add_argument("--ip", default="127.0.0.1",
                   help="address to listen on (default %(default)s: this machine only)")
    p.add_argument("--no-browser", action="store_true", help="do not open a browser; print the address")
    p.add_argument("--theme", choices=("light", "dark"), default="light", help="page theme (default %(default)s)")


def voila_command(notebook: Path, port: int, ip: str, browser: bool, theme: str) -> list[str]:
    """The Voila server command line for ``notebook``."""
    cmd = [sys.executable, "-m", "voila", str(notebook), f"--port={int(port)}", f"--Voila.ip={ip}",
           f"--theme={theme}", "--Voila.port_retries=0", "--show_tracebacks=False"]
    if not browser:
        cmd.append("--no-browser")
    return cmd


def serve(project_dir: str | os.PathLike, port: int = DEFAULT_PORT, ip: str = "127.0.0.1", browser: bool = True,
          theme: str = "light") -> int:
    """Serve the App on ``project_dir`` until interrupted; returns Voila's exit code."""
    from ..project import Project, ProjectError

    project = Project(project_dir)
    if not project.has("catalog"):
        raise ProjectError(f"{project.path('catalog')}: no catalog yet; run `ptl ingest` (or `ptl run`) first")
    from ..extras import ensure

    ensure("voila", "ptl app")
    if importlib.util.find_spec("ptl_widgets") is None:
        raise RuntimeError("ptl_widgets is not importable: reinstall pocket-timelapse")
    if ip not in ("127.0.0.1", "localhost", "::1"):
        print(f"ptl app: listening on {ip}: anyone who can reach it can see and tag this project's photos",
              file=sys.stderr)
    with tempfile.TemporaryDirectory(prefix="ptl-app-") as tmp:
        notebook = Path(tmp) / "pocket-timelapse.ipynb"
        notebook.write_text(json.dumps(app_notebook(), indent=1))
        env = dict(os.environ, **{ENV_PROJECT: str(project.root)})
        host = f"[{ip}]" if ":" in ip else ip
        print(f"serving the app on {project.root} at http://{host}:{port}/ (Ctrl+C stops it)", flush=True)
        proc = subprocess.Popen(voila_command(notebook, port, ip, browser, theme), env=env, cwd=tmp,
                                stdin=subprocess.DEVNULL)
        # a terminated `ptl app` takes its server (and the server's kernels) with it
        previous = signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
        try:
            return proc.wait()
        except KeyboardInterrupt:
            return 0
        finally:
            signal.signal(signal.SIGTERM, previous)
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    proc.kill()


def run(args: argparse.Namespace) -> int:
    return serve(args.project_dir, port=args.port, ip=args.ip, browser=not args.no_browser, theme=args.theme)
