"""A real JupyterLab and Chromium for the labelling panel's browser test and benchmark.

:class:`LabSession` starts JupyterLab on a free localhost port with a token, in a
temporary root folder holding one notebook, and opens it in Debian's Chromium through
Playwright (never ``playwright install``: it downloads browsers). :class:`PanelPage`
drives the panel as a person would.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Sequence
from pathlib import Path
from typing import Any

CHROMIUM_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    # A background tab must keep playing video and running timers at full rate.
    "--autoplay-policy=no-user-gesture-required",
]
MISSING_CHROMIUM = "Chromium not installed: apt install chromium"


def chromium_path() -> str | None:
    """Debian's Chromium, or ``None``."""
    return shutil.which("chromium")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def write_notebook(path: Path, cells: Sequence[str]) -> None:
    """A notebook of code cells, for the python3 kernel."""
    nb = {
        "cells": [
            {"cell_type": "code", "execution_count": None, "id": f"c{i}", "metadata": {},
             "outputs": [], "source": src}
            for i, src in enumerate(cells)
        ],
        "metadata": {
            "kernelspec": {"display_name": "Python 3", "language": "python", "name": "python3"},
            "language_info": {"name": "python"},
        },
        "nbformat": 4,
        "nbformat_minor": 5,
    }
    path.write_text(json.dumps(nb, indent=1))


# Finds the panel's player and reports what the test needs to know about it.
PLAYER_STATE_JS = """
() => {
  const root = document.querySelector('.prefrl-pair');
  if (!root) return null;
  const vids = [...root.querySelectorAll('video.prefrl-visible')];
  return {
    token: root.dataset.token || '',
    queryId: root.dataset.queryId || '',
    upcoming: root.dataset.upcoming || '',
    ready: root.classList.contains('prefrl-ready'),
    times: vids.map(v => v.currentTime),
    paused: vids.map(v => v.paused),
    rates: vids.map(v => v.playbackRate),
    frame: root.querySelector('.prefrl-frame').textContent,
    waiting: root.querySelector('.prefrl-waiting').textContent,
  };
}
"""

# Mean and spread of the visible left clip's pixels: black video has both near 0.
FRAME_STATS_JS = """
() => {
  const v = document.querySelector('.prefrl-pair video.prefrl-video-left.prefrl-visible');
  if (!v || v.readyState < 2) return null;
  const c = document.createElement('canvas');
  c.width = v.videoWidth; c.height = v.videoHeight;
  const g = c.getContext('2d');
  g.drawImage(v, 0, 0);
  const d = g.getImageData(0, 0, c.width, c.height).data;
  let s = 0, s2 = 0, n = 0;
  for (let i = 0; i < d.length; i += 4) {
    const y = (d[i] + d[i + 1] + d[i + 2]) / 3; s += y; s2 += y * y; n++;
  }
  const m = s / n;
  return {mean: m, std: Math.sqrt(Math.max(0, s2 / n - m * m)), w: c.width, h: c.height};
}
"""


class LabSession:
    """JupyterLab serving one notebook, and a Chromium page showing it.

    Args:
        workdir: Empty folder to serve (the notebook and the session database go here).
        cells: The notebook's code cells, or a path to an existing notebook to serve a
            copy of (e.g. the course's quickstart).
        env: Extra environment variables for the server and its kernels.
    """

    def __init__(self, workdir: Path, cells: Sequence[str] | Path,
                 env: dict[str, str] | None = None):
        self.workdir = workdir
        self.port = free_port()
        self.token = secrets.token_hex(16)
        if isinstance(cells, Path):
            self.notebook = workdir / cells.name
            shutil.copy(cells, self.notebook)
        else:
            self.notebook = workdir / "panel.ipynb"
            write_notebook(self.notebook, cells)
        self.log_path = workdir / "jupyter.log"
        self._env = dict(os.environ)
        # The test answers itself: no synthetic teacher may answer through the panel.
        self._env.pop("PREFRL_AUTO_TEACHER", None)
        self._env.update({
            "MUJOCO_GL": "egl",
            "JUPYTER_CONFIG_DIR": str(workdir / ".jupyter-config"),
            "JUPYTER_RUNTIME_DIR": str(workdir / ".jupyter-runtime"),
            "PYDEVD_DISABLE_FILE_VALIDATION": "1",
        })
        self._env.update(env or {})
        self.server: subprocess.Popen[bytes] | None = None
        self._pw: Any = None
        self.browser: Any = None
        self.page: Any = None
        self.console: list[str] = []

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, timeout: float = 60.0) -> None:
        jupyter = Path(sys.executable).with_name("jupyter")
        cmd = [
            str(jupyter), "lab", "--no-browser", "--allow-root",
            f"--ServerApp.port={self.port}", "--ServerApp.port_retries=0",
            "--ServerApp.ip=127.0.0.1", f"--IdentityProvider.token={self.token}",
            f"--ServerApp.root_dir={self.workdir}",
            "--LabApp.news_url=", "--LabApp.check_for_updates_class=jupyterlab.NeverCheckForUpdate",
        ]
        log = self.log_path.open("wb")
        self.server = subprocess.Popen(
            cmd, cwd=self.workdir, env=self._env, stdout=log, stderr=subprocess.STDOUT,
            start_new_session=True,  # so stop() can end the server and its kernels together
        )
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.server.poll() is not None:
                raise RuntimeError(f"JupyterLab exited early:\n{self.log_path.read_text()}")
            try:
                self.api("status")
                return
            except OSError:
                time.sleep(0.3)
        raise TimeoutError(f"JupyterLab did not answer within {timeout} s:\n"
                           f"{self.log_path.read_text()}")

    def api(self, path: str) -> Any:
        url = f"{self.base_url}/api/{path}?token={self.token}"
        with urllib.request.urlopen(url, timeout=5) as r:
            return json.loads(r.read() or b"null")

    def add_notebook(self, name: str, cells: Sequence[str]) -> Path:
        """Another notebook in the served folder (each page that opens one gets a kernel of
        its own)."""
        path = self.workdir / name
        write_notebook(path, cells)
        return path

    def _launch(self) -> Any:
        from playwright.sync_api import sync_playwright

        if self.browser is None:
            exe = chromium_path()
            if exe is None:
                raise RuntimeError(MISSING_CHROMIUM)
            self._pw = sync_playwright().start()
            self.browser = self._pw.chromium.launch(executable_path=exe, args=CHROMIUM_FLAGS)
        return self.browser

    def new_page(self, url_path: str, viewport: tuple[int, int] = (1280, 1400)) -> Any:
        """A new page at ``url_path`` of the server (the first one is also :attr:`page`);
        its console messages go to :attr:`console`, prefixed by ``url_path`` from the
        second page on."""
        browser = self._launch()
        page = browser.new_page(viewport={"width": viewport[0], "height": viewport[1]})
        tag = f"[{url_path}] " if self.page is not None else ""
        page.on("console", lambda m: self.console.append(f"{tag}{m.type}: {m.text}"))
        page.on("pageerror", lambda e: self.console.append(f"{tag}pageerror: {e}"))
        # JupyterLab's page loads slowly on a loaded machine, more so beside other pages.
        page.goto(f"{self.base_url}/{url_path}?token={self.token}", timeout=120_000)
        if self.page is None:
            self.page = page
        return page

    def open_browser(self, url_path: str, viewport: tuple[int, int] = (1280, 1400)) -> Any:
        return self.new_page(url_path, viewport)

    def kernel_of(self, name: str) -> dict[str, Any] | None:
        """The kernel of the notebook called ``name``, as the server reports it."""
        try:
            sessions = self.api("sessions")
        except OSError:  # the server is busy starting the kernel: ask again
            return None
        for session in sessions or []:
            if Path(session.get("path", "")).name == name:
                kernel: dict[str, Any] = session["kernel"]
                return kernel
        return None

    def open_notebook(self, ui: str = "lab", notebook: Path | None = None,
                      viewport: tuple[int, int] = (1280, 1400)) -> Any:
        """Open a notebook (default: the one this session was made with) in JupyterLab
        (``ui="lab"``) or Notebook 7 in a new page, and run all its cells."""
        name = (notebook or self.notebook).name
        path = {"lab": "lab/tree", "notebook": "notebooks"}[ui]
        if ui == "lab" and notebook not in (None, self.notebook):
            # A workspace of its own: the default one would reopen every notebook opened
            # so far, in tabs of this page.
            path = f"lab/workspaces/{Path(name).stem}/tree"
        page = self.new_page(f"{path}/{name}", viewport)
        page.wait_for_selector(".jp-Notebook .jp-Cell", timeout=180_000)
        # Run All before the page's kernel connection is up runs nothing: wait for the
        # server to see the page connected to an idle kernel, and try again if need be.
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            kernel = self.kernel_of(name)
            if kernel and kernel.get("connections", 0) > 0 and (
                kernel.get("execution_state") == "idle"
            ):
                break
            time.sleep(0.3)
        for _attempt in range(3):
            page.click(".lm-MenuBar-itemLabel:text-is('Run')")
            page.click(".lm-Menu-itemLabel:text-is('Run All Cells')")
            try:
                page.wait_for_function(
                    "() => [...document.querySelectorAll('.jp-InputPrompt')]"
                    ".some(p => /\\[(\\*|\\d+)\\]/.test(p.textContent))",
                    timeout=15_000,
                )
                return page
            except Exception:  # noqa: BLE001 - not started yet: click again
                page.keyboard.press("Escape")
        raise RuntimeError(f"the cells of {name} did not start running")

    def kernel_connection_file(self) -> Path:
        sessions = self.api("sessions")
        if not sessions:
            raise RuntimeError("no kernel session is running")
        kid = sessions[0]["kernel"]["id"]
        return self.workdir / ".jupyter-runtime" / f"kernel-{kid}.json"

    def stop(self) -> None:
        for closer in (
            lambda: self.browser and self.browser.close(),
            lambda: self._pw and self._pw.stop(),
        ):
            try:
                closer()
            except Exception:  # noqa: BLE001 - shutting down; the server must still stop
                pass
        if self.server is not None and self.server.poll() is None:
            os.killpg(self.server.pid, signal.SIGTERM)
            try:
                self.server.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(self.server.pid, signal.SIGKILL)
                self.server.wait(5)


class PanelPage:
    """A person at the panel: waits for pairs, presses keys, clicks buttons."""

    def __init__(self, page: Any):
        self.page = page

    def state(self) -> dict[str, Any] | None:
        return self.page.evaluate(PLAYER_STATE_JS)

    def frame_stats(self) -> dict[str, float] | None:
        return self.page.evaluate(FRAME_STATS_JS)

    def wait_ready(self, *, other_than: str = "", timeout: float = 60.0) -> dict[str, Any]:
        """Wait until a pair other than ``other_than`` is on screen and playable."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            st = self.state()
            if st and st["ready"] and st["token"] and st["token"] != other_than:
                return st
            time.sleep(0.05)
        raise TimeoutError(f"no new pair became ready within {timeout} s (last: {self.state()})")

    def wait_video_playing(self, timeout: float = 30.0) -> dict[str, Any]:
        """Wait until both visible clips advance and the left one is not black."""
        deadline = time.monotonic() + timeout
        last: Any = None
        while time.monotonic() < deadline:
            a = self.state()
            time.sleep(0.4)
            b = self.state()
            stats = self.frame_stats()
            last = (a, b, stats)
            if (
                a and b and a["token"] == b["token"] and len(b["times"]) == 2
                and all(t1 != t0 for t0, t1 in zip(a["times"], b["times"], strict=True))
                and stats and stats["mean"] > 8 and stats["std"] > 4
            ):
                return {"before": a, "after": b, "frame": stats}
        raise TimeoutError(f"the clips did not play within {timeout} s: {last}")

    def focus(self) -> None:
        """Click the panel where it has no button, as a person does before using keys.

        The panel is scrolled into view first: in a long notebook it may sit outside the
        window (a click on an element there fails), and its empty lines have no size.
        """
        panel = self.page.locator(".prefrl-pair").first
        panel.scroll_into_view_if_needed()
        panel.click(position={"x": 6, "y": 6})

    def plots_drawn(self) -> dict[str, Any]:
        """The live plots as the page shows them: how many times the browser drew them,
        their titles, how many uPlot charts are on the page and how many of them have ink
        (pixels other than the background) on their canvas."""
        return self.page.evaluate(
            """() => {
              const root = document.querySelector('.prefrl-live-plots');
              if (!root) return {drawn: 0, titles: [], charts: 0, inked: 0};
              const canvases = [...root.querySelectorAll('.uplot canvas')];
              const inked = canvases.filter((c) => {
                const px = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
                for (let i = 3; i < px.length; i += 4 * 7) if (px[i] > 0) return true;
                return false;
              }).length;
              return {drawn: Number(root.dataset.drawn || 0),
                      titles: [...root.querySelectorAll('.prefrl-plot-title')]
                                .map((t) => t.textContent),
                      charts: root.querySelectorAll('.uplot').length, inked};
            }"""
        )
