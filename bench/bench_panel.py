"""The labelling panel's latency in a real browser, while the workbench trains.

Run from the repository root (needs Debian's Chromium: ``apt install chromium``)::

    .venv/bin/python -m bench.bench_panel

JupyterLab and Chromium are set up as in ``tests/test_browser.py``: a notebook builds an
InvertedPendulum-v5 workbench (96×96 clips) and shows ``wb.panel()``. Two numbers:

1. **answer → next pair visible**: from the key press (a capturing listener on the page
   takes the time before the panel sees the key) to the first animation frame in which the
   next pair is on screen with a decoded frame. Each answer waits until the panel holds
   the next pair, as it normally does while a person looks at the current one (a person
   answers in 3–5 s); answers that found none ready are counted apart. Target: median
   ≤ 100 ms.
2. **kernel responsiveness** while RL, reward fitting, clip preparation and the panel's
   refresh thread run: the round trip of a trivial ``1 + 1`` execution, measured both from
   a second kernel client (jupyter_client) and through the page (Ctrl+Enter on a cell until
   its prompt number changes). Target: ≤ 200 ms.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from tests.lab_browser import MISSING_CHROMIUM, LabSession, PanelPage, chromium_path

NOTEBOOK_CELL = """\
import torch
torch.set_num_threads(1)
from prefrl_nb import Config, Workbench
wb = Workbench(
    Config(env_id="InvertedPendulum-v5", total_timesteps=400_000, label_budget={budget},
           initial_label_fraction=0.3, labels_done_at=0.05, clip_size=(96, 96), seed=0),
    db_path="session.sqlite",
)
wb.start()
panel = wb.panel()
panel"""

LATENCY_PROBE_JS = """
() => {
  window.__prefrlLatency = [];
  document.addEventListener('keydown', (e) => {
    if (!['ArrowLeft', 'ArrowRight', 'ArrowDown', 'ArrowUp'].includes(e.key)) return;
    const t0 = performance.now();
    const root = document.querySelector('.prefrl-pair');
    const before = root.dataset.token;
    const preloaded = Boolean(root.dataset.upcoming);
    const check = () => {
      const v = root.querySelector('video.prefrl-video-left.prefrl-visible');
      if (root.dataset.token && root.dataset.token !== before
          && root.classList.contains('prefrl-ready') && v && v.readyState >= 2) {
        window.__prefrlLatency.push([performance.now() - t0, preloaded]);
      } else {
        requestAnimationFrame(check);
      }
    };
    requestAnimationFrame(check);
  }, true);
}
"""


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def summary(name: str, ms: list[float], target: float) -> str:
    return (f"{name}: median {statistics.median(ms):.0f} ms, p95 {pct(ms, 95):.0f} ms, "
            f"max {max(ms):.0f} ms over {len(ms)} (target median <= {target:.0f} ms)")


def kernel_round_trips(lab: LabSession, n: int) -> list[float]:
    from jupyter_client import BlockingKernelClient

    kc = BlockingKernelClient(connection_file=str(lab.kernel_connection_file()))
    kc.load_connection_file()
    kc.start_channels()
    try:
        kc.wait_for_ready(timeout=30)
        out = []
        for _ in range(n):
            t0 = time.perf_counter()
            reply = kc.execute_interactive("1 + 1", timeout=30, output_hook=lambda _m: None)
            out.append(1000 * (time.perf_counter() - t0))
            assert reply["content"]["status"] == "ok", reply
            time.sleep(0.3)
        return out
    finally:
        kc.stop_channels()


def page_round_trips(page: Any, n: int) -> list[float]:
    prompt = ".jp-Notebook .jp-Cell:nth-child(2) .jp-InputPrompt"
    out = []
    for _ in range(n):
        before = page.inner_text(prompt)
        page.click(".jp-Notebook .jp-Cell:nth-child(2) .jp-InputArea-editor")
        t0 = time.perf_counter()
        page.keyboard.press("Control+Enter")
        page.wait_for_function(
            "([sel, before]) => { const t = document.querySelector(sel).textContent;"
            " return t !== before && /\\[\\d+\\]/.test(t); }",
            arg=[prompt, before], polling="raf", timeout=30_000,
        )
        out.append(1000 * (time.perf_counter() - t0))
        page.keyboard.press("Escape")
        time.sleep(0.3)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--answers", type=int, default=50)
    parser.add_argument("--cells", type=int, default=20)
    args = parser.parse_args()
    if chromium_path() is None:
        raise SystemExit(MISSING_CHROMIUM)
    with tempfile.TemporaryDirectory(prefix="prefrl-bench-panel-") as tmp:
        cell = NOTEBOOK_CELL.format(budget=args.answers + 20)
        lab = LabSession(Path(tmp), [cell, "1 + 1"])
        lab.start()
        try:
            page = lab.open_notebook("lab")
            person = PanelPage(page)
            person.wait_ready(timeout=120)
            person.wait_video_playing()
            page.evaluate(LATENCY_PROBE_JS)
            person.focus()
            keys = ["ArrowLeft", "ArrowRight", "ArrowDown", "ArrowUp"]
            token, not_ready, t_start = "", 0, time.monotonic()
            for i in range(args.answers):
                st = person.wait_ready(other_than=token)
                token = st["token"]
                time.sleep(0.3)  # past the panel's double-click guard
                deadline = time.monotonic() + 10
                while not (person.state() or {}).get("upcoming") and time.monotonic() < deadline:
                    time.sleep(0.05)
                if not (person.state() or {}).get("upcoming"):
                    not_ready += 1
                page.keyboard.press(keys[i % 4])
            person.wait_ready(other_than=token)
            measured = page.evaluate("() => window.__prefrlLatency")
            latency = [ms for ms, _ in measured]
            preloaded = [ms for ms, ready in measured if ready]
            answering_s = time.monotonic() - t_start
            status = page.inner_text(".prefrl-status")

            kernel_ms = kernel_round_trips(lab, args.cells)
            page_ms = page_round_trips(page, max(5, args.cells // 2))
            status_after = page.inner_text(".prefrl-status")
        finally:
            lab.stop()

    print(summary("answer -> next pair visible, all answers", latency, 100))
    if preloaded:
        print(summary("answer -> next pair visible, next pair already in the browser",
                      preloaded, 100))
    print(f"  {args.answers} answers in {answering_s:.0f} s; {len(latency) - len(preloaded)} "
          f"came before the next pair had reached the browser ({not_ready} of them after "
          "waiting 10 s: the label schedule had none to ask)")
    print(summary("kernel round trip of `1 + 1` (jupyter_client)", kernel_ms, 200))
    print(summary("cell `1 + 1` through the page (Ctrl+Enter to prompt)", page_ms, 200))
    print(f"status before: {status}")
    print(f"status after:  {status_after}")


if __name__ == "__main__":
    main()
