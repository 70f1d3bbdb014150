"""The browser-test harness: a real JupyterLab driven by a real Chromium (Playwright).

The fixtures that use it are in conftest.py; this module holds the machinery so tests can import helpers
(``from harness import real_errors``).

Everything skips with the reason when Chromium, Playwright or the built JavaScript is absent.
"""

from __future__ import annotations

import json
import os
import secrets
import socket
import subprocess
import sys
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
CHROMIUM = Path(os.environ.get("PTL_CHROMIUM", "/usr/bin/chromium"))
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
]
# console messages that say nothing about our widgets (Lab's own offline fetches)
IGNORED_CONSOLE = ("favicon", "Failed to load resource: the server responded with a status of 404",
                   "[Violation]")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))


@dataclass
class LabServer:
    """A running JupyterLab: its URL, token, notebook folder and environment."""

    url: str
    token: str
    root: Path
    home: Path
    runtime: Path
    proc: subprocess.Popen
    log: Path

    def api(self, path: str, method: str = "GET", body: dict | None = None):
        req = urllib.request.Request(f"{self.url}{path}", method=method,
                                     data=None if body is None else json.dumps(body).encode(),
                                     headers={"Authorization": f"token {self.token}"})
        with urllib.request.urlopen(req, timeout=10) as r:
            data = r.read()
        return json.loads(data) if data else None


def start_lab(base: Path, extra_pythonpath: list[Path] = ()) -> LabServer:
    """Start JupyterLab in a fresh temporary world under ``base`` and wait until it answers."""
    home, root, runtime = base / "home", base / "notebooks", base / "runtime"
    settings = home / ".jupyter" / "lab" / "user-settings"
    for d in (home, root, runtime, settings):
        d.mkdir(parents=True, exist_ok=True)
    # no news, no update checks, no announcements: the test machine is offline
    _write_json(settings / "@jupyterlab" / "apputils-extension" / "notification.jupyterlab-settings",
                {"fetchNews": "false", "checkForUpdates": False})
    port, token = free_port(), secrets.token_hex(16)
    env = dict(os.environ)
    env.update({
        "HOME": str(home),
        "JUPYTERLAB_SETTINGS_DIR": str(settings),
        "JUPYTERLAB_WORKSPACES_DIR": str(home / "workspaces"),
        "JUPYTER_RUNTIME_DIR": str(runtime),
        "JUPYTER_CONFIG_DIR": str(home / ".jupyter"),
        "IPYTHONDIR": str(home / ".ipython"),
        "PYTHONPATH": os.pathsep.join([str(REPO), *map(str, extra_pythonpath),
                                       *filter(None, [os.environ.get("PYTHONPATH")])]),
        "ANYWIDGET_HMR": "0",
        "MPLBACKEND": "Agg",
    })
    log = base / "lab.log"
    cmd = [sys.executable, "-m", "jupyter", "lab", "--no-browser", "--allow-root",
           "--ServerApp.ip=127.0.0.1", f"--ServerApp.port={port}", "--ServerApp.port_retries=0",
           f"--IdentityProvider.token={token}", f"--ServerApp.root_dir={root}",
           "--LabApp.expose_app_in_browser=True", "--ServerApp.disable_check_xsrf=True",
           "--LabApp.news_url=", "--LabApp.check_for_updates_class=jupyterlab.NeverCheckForUpdate",
           f"--ServerApp.websocket_max_message_size={256 * 2**20}"]
    proc = subprocess.Popen(cmd, env=env, cwd=root, stdout=open(log, "wb"), stderr=subprocess.STDOUT)
    server = LabServer(f"http://127.0.0.1:{port}", token, root, home, runtime, proc, log)
    deadline = time.time() + 60
    while time.time() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"JupyterLab exited with {proc.returncode}:\n{log.read_text()[-3000:]}")
        try:
            server.api("/api/status")
            return server
        except OSError:
            time.sleep(0.25)
    proc.terminate()
    raise RuntimeError(f"JupyterLab did not answer within 60 s:\n{log.read_text()[-3000:]}")


def stop_lab(server: LabServer) -> None:
    server.proc.terminate()
    try:
        server.proc.wait(10)
    except subprocess.TimeoutExpired:
        server.proc.kill()


def require_browser_stack() -> None:
    """Skip (with the reason) when something the browser tests need is missing."""
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} not found (apt-get install -y chromium, or set PTL_CHROMIUM)")
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        pytest.skip("playwright is not installed (pip install playwright; the browser is the Debian chromium)")
    missing = [p.name for p in (REPO / "ptl_widgets" / "static").glob("*.js")] == []
    if missing:
        pytest.skip("ptl_widgets/static/*.js not built (npm ci && npm run build)")


class KernelError(RuntimeError):
    """Code run in the notebook's kernel raised; the message holds the traceback."""


@dataclass
class NotebookPage:
    """One notebook open in one browser page, with its kernel reachable from the test."""

    lab: LabSession
    name: str
    page: object
    kernel_id: str
    client: object
    console_errors: list[str] = field(default_factory=list)

    # -- the page --------------------------------------------------------------------------------
    def run_all(self, timeout_s: float = 120) -> None:
        """Run every cell (Lab's own command) and wait until the kernel is idle again."""
        self.page.evaluate("window.jupyterapp.commands.execute('notebook:run-all-cells')")
        self.wait_idle(timeout_s)

    def run_cell(self, index: int, wait_for: str | None = None, timeout_s: float = 120) -> float:
        """Run cell ``index``; with ``wait_for`` (a CSS selector), return the ms from the command to it appearing.

        The clock is the page's own (performance.now), so the time is what a user would see.
        """
        js = """async ([index, sel, timeout]) => {
          const app = window.jupyterapp;
          const panel = app.shell.currentWidget;
          panel.content.activeCellIndex = index;
          const t0 = performance.now();
          await app.commands.execute('notebook:run-cell');
          if (!sel) return performance.now() - t0;
          const node = panel.content.widgets[index].node;
          return await new Promise((resolve, reject) => {
            const hit = () => node.querySelector(sel);
            if (hit()) return resolve(performance.now() - t0);
            const obs = new MutationObserver(() => {
              if (hit()) { obs.disconnect(); resolve(performance.now() - t0); }
            });
            obs.observe(node, { subtree: true, childList: true, attributes: true });
            setTimeout(() => { obs.disconnect(); reject(new Error('timeout waiting for ' + sel)); }, timeout);
          });
        }"""
        ms = self.page.evaluate(js, [index, wait_for, timeout_s * 1000])
        self.wait_idle(timeout_s)
        return float(ms)

    def wait_idle(self, timeout_s: float = 120) -> None:
        deadline = time.time() + timeout_s
        while time.time() < deadline:
            if self.lab.server.api(f"/api/kernels/{self.kernel_id}")["execution_state"] == "idle":
                # the state can flip to idle between queued cells: confirm once more
                time.sleep(0.2)
                if self.lab.server.api(f"/api/kernels/{self.kernel_id}")["execution_state"] == "idle":
                    return
            time.sleep(0.1)
        raise TimeoutError(f"kernel of {self.name} still busy after {timeout_s} s")

    def cell_errors(self) -> list[str]:
        """Error outputs shown in the notebook (tracebacks rendered by Lab)."""
        return self.page.eval_on_selector_all(
            ".jp-OutputArea-output[data-mime-type='application/vnd.jupyter.stderr']",
            "els => els.map(e => e.innerText)")

    def screenshot(self, name: str, selector: str | None = None) -> Path:
        path = self.lab.out_dir / f"{name}.png"
        if selector:
            self.page.locator(selector).first.screenshot(path=str(path))
        else:
            self.page.screenshot(path=str(path), full_page=True)
        return path

    # -- the kernel ------------------------------------------------------------------------------
    def execute(self, code: str, timeout_s: float = 60) -> str:
        """Run ``code`` in the notebook's kernel (its globals); return what it printed."""
        out: list[str] = []
        error: list[str] = []

        def hook(msg):
            t, c = msg["msg_type"], msg["content"]
            if t == "stream":
                out.append(c["text"])
            elif t == "error":
                error.append("\n".join(c["traceback"]))
            elif t == "execute_result":
                out.append(c["data"].get("text/plain", ""))

        reply = self.client.execute_interactive(code, timeout=timeout_s, output_hook=hook, store_history=False)
        if error or reply["content"]["status"] != "ok":
            raise KernelError(f"kernel error running:\n{code}\n" + "\n".join(error))
        return "".join(out)

    def eval(self, expr: str, timeout_s: float = 60):
        """The value of a JSON-serialisable Python expression in the notebook's kernel."""
        marker = "@@PTL_JSON@@"
        text = self.execute(f"import json as _j\nprint({marker!r} + _j.dumps({expr}, default=str))", timeout_s)
        return json.loads(text.split(marker, 1)[1])

    def wait_for(self, expr: str, timeout_s: float = 30, interval_s: float = 0.1):
        """Poll a Python expression in the kernel until it is truthy; return its value."""
        deadline = time.time() + timeout_s
        while True:
            value = self.eval(expr)
            if value or time.time() > deadline:
                if not value:
                    raise TimeoutError(f"{expr} still falsy after {timeout_s} s")
                return value
            time.sleep(interval_s)


class LabSession:
    """Opens notebooks in the shared lab for one test and cleans up after it."""

    def __init__(self, server: LabServer, browser, out_dir: Path):
        self.server = server
        self.browser = browser
        self.out_dir = out_dir
        self.pages: list[NotebookPage] = []

    def write_notebook(self, name: str, cells: list[str]) -> Path:
        import nbformat

        nb = nbformat.v4.new_notebook()
        nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
        nb.cells = [nbformat.v4.new_code_cell(c) for c in cells]
        path = self.server.root / name
        nbformat.write(nb, path)
        return path

    def open_notebook(self, cells: list[str], name: str | None = None, timeout_s: float = 90) -> NotebookPage:
        """Write a notebook with ``cells``, open it in a new page and wait until its kernel is ready."""
        from jupyter_client import BlockingKernelClient

        name = name or f"test_{len(self.pages)}_{secrets.token_hex(3)}.ipynb"
        self.write_notebook(name, cells)
        page = self.browser.new_page()
        errors: list[str] = []
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(f"page error: {e}"))
        page.goto(f"{self.server.url}/lab/tree/{name}?reset&token={self.server.token}")
        page.wait_for_function("() => window.jupyterapp && window.jupyterapp.shell.currentWidget "
                               "&& window.jupyterapp.shell.currentWidget.sessionContext "
                               "&& window.jupyterapp.shell.currentWidget.sessionContext.session "
                               "&& window.jupyterapp.shell.currentWidget.sessionContext.session.kernel",
                               timeout=timeout_s * 1000)
        kernel_id = page.evaluate("window.jupyterapp.shell.currentWidget.sessionContext.session.kernel.id")
        page.wait_for_function("() => window.jupyterapp.shell.currentWidget.sessionContext.session.kernel"
                               ".connectionStatus === 'connected' && window.jupyterapp.shell.currentWidget"
                               ".sessionContext.session.kernel.status === 'idle'", timeout=timeout_s * 1000)
        conn = self.server.runtime / f"kernel-{kernel_id}.json"
        deadline = time.time() + 30
        while not conn.exists() and time.time() < deadline:
            time.sleep(0.1)
        client = BlockingKernelClient(connection_file=str(conn))
        client.load_connection_file()
        client.start_channels()
        client.wait_for_ready(timeout=60)
        nbp = NotebookPage(self, name, page, kernel_id, client, errors)
        self.pages.append(nbp)
        return nbp

    def show(self, cells: list[str], wait_for: str, timeout_s: float = 60, name: str | None = None) -> NotebookPage:
        """Open a notebook of ``cells``, run them all, wait for ``wait_for`` (a CSS selector) and check no cell
        raised: what every widget test starts with."""
        nb = self.open_notebook(cells, name=name)
        nb.run_all()
        nb.page.wait_for_selector(wait_for, timeout=timeout_s * 1000)
        errors = nb.cell_errors()
        assert errors == [], f"cells raised: {errors}"
        return nb

    def close(self) -> None:
        for p in self.pages:
            try:
                p.client.stop_channels()
                self.server.api(f"/api/kernels/{p.kernel_id}", method="DELETE")
            except OSError:
                pass
            p.page.close()
        self.pages.clear()


def real_errors(messages: list[str]) -> list[str]:
    return [m for m in messages if not any(s in m for s in IGNORED_CONSOLE)]




def panel_point(page, selector: str, x: float, y: float) -> tuple[float, float]:
    """Page coordinates of data point (x, y) in the explorer's scatter panel matching ``selector``."""
    panel = page.locator(selector).first
    box = panel.bounding_box()
    plot = json.loads(panel.get_attribute("data-plot"))
    px = plot["x"] + (x - plot["x0"]) / (plot["x1"] - plot["x0"]) * plot["w"]
    py = plot["y"] + plot["h"] - (y - plot["y0"]) / (plot["y1"] - plot["y0"]) * plot["h"]
    return box["x"] + px, box["y"] + py


def brush(page, selector: str, x0: float, y0: float, x1: float, y1: float, modifier: str | None = None) -> None:
    """Drag a rectangle from data point (x0, y0) to (x1, y1) in a scatter panel, with a key held if asked."""
    ax, ay = panel_point(page, selector, x0, y0)
    bx, by = panel_point(page, selector, x1, y1)
    if modifier:
        page.keyboard.down(modifier)
    page.mouse.move(ax, ay)
    page.mouse.down()
    page.mouse.move((ax + bx) / 2, (ay + by) / 2, steps=3)
    page.mouse.move(bx, by, steps=3)
    page.mouse.up()
    if modifier:
        page.keyboard.up(modifier)
