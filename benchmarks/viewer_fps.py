"""The live viewer's frame rates in a real Chromium: frames received and drawn per second.

Serves the viewer (``WebSocketSink`` with the viewer's page, a BEAT2 take looped at 30 fps and a
robot with the example description commanded alongside), opens it in Debian's Chromium
(``/usr/bin/chromium``, headless, via Playwright) and, after --warmup-s, samples the page for
--seconds. Prints one JSON line: frames received/s and drawn/s, the page's time to pose the
body and the robot per frame (``apply_ms``) and in three.js's render call (``draw_ms``), the
WebGL implementation that drew (SwiftShader, software, unless --gpu), and the viewport.

    python benchmarks/viewer_fps.py [--seconds 10] [--size 1200x900] [--aa] [--gpu]

Without --gpu the browser draws with SwiftShader on the CPU (as in the tests), which is far
slower than any GPU: its drawn rate is a floor, not what a desktop shows. The page always draws
the newest frame, so a slow draw skips frames rather than falling behind the stream.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

import numpy as np

from speechact.driver.sinks.avatar import VIEWER_DIR
from speechact.driver.sinks.ws import WebSocketSink
from speechact.driver.sources import MotionFileSource
from speechact.retarget_robot.description import example_robot_path, load_robot

REPO = Path(__file__).resolve().parents[1]
TAKE = REPO / "tests" / "data" / "2_scott_0_1_1_f300-600.npz"
CHROMIUM = "/usr/bin/chromium"
BASE_ARGS = ["--headless", "--no-sandbox", "--no-first-run", "--disable-background-networking"]
SOFTWARE_GL = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader"]


class _Robot:
    """The example robot's description, with a slowly swinging command (what the page draws)."""

    name = "robot"

    def __init__(self) -> None:
        self.robot = load_robot(example_robot_path("dxl_upper_body"))
        self.t0 = time.monotonic()

    def last_command_rad(self) -> dict:
        t = time.monotonic() - self.t0
        cmd = self.robot.neutral_rad
        for j in self.robot.joints:
            lo, hi = j.min_rad, j.max_rad
            cmd[j.name] = 0.5 * (lo + hi) + 0.4 * (hi - lo) * np.sin(1.5 * t + j.id)
        return cmd


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="sampling time (default 10)")
    ap.add_argument("--warmup-s", type=float, default=3.0, help="time before sampling (default 3)")
    ap.add_argument("--size", default="1200x900", help="browser viewport WxH (default 1200x900)")
    ap.add_argument("--aa", action="store_true", help="antialiasing on (the page's default; off here)")
    ap.add_argument("--gpu", action="store_true", help="let Chromium use the GPU instead of SwiftShader")
    args = ap.parse_args(argv)
    w, h = (int(v) for v in args.size.lower().split("x"))
    from playwright.sync_api import sync_playwright

    sink = WebSocketSink("127.0.0.1", 0, name="viewer", static_dir=VIEWER_DIR, robot_sinks=[_Robot()])
    sink.announce = None
    sink.open()
    frames = [b[0] for b in MotionFileSource(TAKE, realtime=False).frames()]
    stop = threading.Event()

    def engine() -> None:
        i, t0 = 0, time.monotonic()
        while not stop.is_set():
            sink.write(frames[i % len(frames)])
            i += 1
            stop.wait(max(0.0, t0 + i / 30 - time.monotonic()))

    t = threading.Thread(target=engine, name="bench-engine")
    t.start()
    try:
        with sync_playwright() as pw:
            chrome_args = BASE_ARGS + ([] if args.gpu else SOFTWARE_GL)
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=chrome_args, timeout=30_000)
            try:
                page = browser.new_page(viewport={"width": w, "height": h})
                page.goto(sink.http_url + ("" if args.aa else "?aa=0"), timeout=30_000)
                page.wait_for_function("window.speechact && speechact.rendered >= 1", timeout=30_000)
                time.sleep(args.warmup_s)
                probe = "({f: speechact.frames, r: speechact.rendered, t: performance.now()})"
                a = page.evaluate(probe)
                time.sleep(args.seconds)
                b = page.evaluate(probe)
                info = page.evaluate(
                    "({gl: speechact.glRenderer, apply: speechact.applyMs, draw: speechact.drawMs,"
                    " cw: document.getElementById('view').clientWidth,"
                    " ch: document.getElementById('view').clientHeight})"
                )
            finally:
                browser.close()
    finally:
        stop.set()
        t.join(5)
        sink.close()
    dt = (b["t"] - a["t"]) / 1000
    row = {
        "row": "viewer_fps",
        "stream_fps": 30,
        "received_fps": round((b["f"] - a["f"]) / dt, 2),
        "drawn_fps": round((b["r"] - a["r"]) / dt, 2),
        "apply_ms": round(info["apply"], 3),
        "draw_ms": round(info["draw"], 3),
        "webgl": info["gl"],
        "canvas_px": [info["cw"], info["ch"]],
        "antialias": args.aa,
        "seconds": round(dt, 2),
    }
    print(json.dumps(row))
    return 0


if __name__ == "__main__":
    sys.exit(main())
