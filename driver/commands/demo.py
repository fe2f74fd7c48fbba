"""`speechact demo`: the whole product on a fresh machine, with nothing to set up.

Bundled speech (public domain) -> bundled model (ONNX, CPU) -> the example 14-servo Dynamixel
robot on the protocol-level mock bus (the real dynamixel-sdk code talks Protocol 2.0 to a
simulated chain over a pseudo-terminal) + the live browser viewer and WebSocket, with a live
status line, a summary at the end and a BEAT2-layout recording.
"""

from __future__ import annotations

import argparse
import sys
from importlib import resources
from pathlib import Path

from speechact.driver import sync
from speechact.driver.commands.options import add_expressiveness_argument
from speechact.errors import InputError

DEMO_SPEECH = "sense_and_sensibility_01_austen_64kb-0870.wav"
DEMO_ROBOT = "dxl_upper_body.yaml"
DEFAULT_PORT = 8080
BLOCK_MS = 20.0

DESCRIPTION = """\
Run the whole pipeline on the bundled model and a bundled public-domain speech clip:
speech -> SpeechAct (ONNX on the CPU) -> the example Dynamixel upper body on a simulated bus
(the real dynamixel-sdk driver talking Protocol 2.0 to a mock chain) and the live viewer.

Open the printed viewer address in a browser to watch the skeleton and the robot's joints.
The speech plays on the output device (when there is one) delayed by the pipeline's latency L,
so that the sound, the viewer and the robot arrive together.
Ctrl-C stops at any time; the simulated servos return to neutral with torque off either way.
"""

EXAMPLES = """\
examples:
  speechact demo                        the bundled clip, viewer on http://127.0.0.1:8080/
  speechact demo --audio mic            your own voice (needs a microphone and PortAudio)
  speechact demo --audio talk.wav --seconds 20 --stats-json stats.json
  speechact demo --no-viewer --seconds 5
  speechact demo --no-play              silent (the speech is not played)
"""


def bundled_speech() -> Path:
    """The bundled public-domain speech clip (a LibriVox reading, 16 kHz wav)."""
    return Path(str(resources.files("speechact.driver") / "assets" / "speech" / DEMO_SPEECH))


def bundled_robot() -> Path:
    """The bundled example robot description (14 Dynamixel servos, upper body)."""
    return Path(str(resources.files("speechact.config") / "robots" / DEMO_ROBOT))


def _free(port: int) -> bool:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def register(sub) -> None:
    """Add the ``demo`` subcommand to ``sub`` (argparse subparsers); its ``func`` is ``run``."""
    p = sub.add_parser(
        "demo",
        help="run the bundled model on a bundled speech clip, driving a simulated robot and the live viewer",
        description=DESCRIPTION,
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--audio", metavar="mic|PATH", help="microphone or an audio file (default: bundled clip)")
    p.add_argument("--seconds", type=float, metavar="N", help="stop after N seconds (default: whole clip)")
    p.add_argument("--no-viewer", action="store_true", help="do not serve the browser viewer")
    p.add_argument(
        "--port",
        type=int,
        default=None,
        help=f"viewer/WebSocket port on 127.0.0.1 (default {DEFAULT_PORT}, or any free port if it is taken)",
    )
    p.add_argument("--model", metavar="DIR", help="exported model directory (default: the bundled model)")
    add_expressiveness_argument(p)
    p.add_argument("--record", metavar="OUT.npz", default="speechact_demo.npz", help="recording path")
    p.add_argument("--stats-json", metavar="PATH", help="write the stream's stats as JSON")
    p.add_argument("--fast", action="store_true", help="do not pace a file in real time")
    p.add_argument("--quiet", action="store_true", help="no live status line")
    sync.add_arguments(p, play_default="default: on when there is an output device")
    p.set_defaults(func=run)


def _fmt(v, unit="", digits=1) -> str:
    return "-" if v is None else f"{v:.{digits}f}{unit}"


def summary_lines(stats: dict, record: Path) -> list[str]:
    """The end-of-demo summary from ``run_stream``'s stats: audio and frames, compute, latency,
    the robot bus, sync and the recording, one line each (``-`` for a number not measured)."""
    lat = stats.get("latency_ms") or {}
    step = stats.get("step_ms") or {}
    faults = stats.get("faults") or {}
    return [
        f"audio        {_fmt(stats.get('audio_s'), ' s')}  ->  {stats.get('frames', 0)} frames at 30 fps",
        f"compute      real-time factor {_fmt(stats.get('rtf'), '', 3)}, "
        f"window step p50 {_fmt(step.get('p50'), ' ms', 2)} / p99 {_fmt(step.get('p99'), ' ms', 2)}",
        latency_line(stats, lat),
        f"robot bus    {stats.get('bus_writes', 0)} sync writes at {_fmt(stats.get('bus_hz'), ' Hz')}, "
        f"{stats.get('clamped', 0)} commands clamped by the safety filter, "
        f"{stats.get('limit_violations', 0)} limit violations, faults: {faults or 'none'}",
        sync_line(stats),
        f"recording    {record}",
    ]


def latency_line(stats: dict, lat: dict) -> str:
    """From the block that completed a frame's window to the bus write that played it; with a
    constant latency, also the sound -> bus write figure (L + the robot's lateness past due)."""
    p50, p99 = _fmt(lat.get("p50"), " ms"), _fmt(lat.get("p99"), " ms")
    line = f"latency      audio -> bus write p50 {p50} / p99 {p99}"
    s = stats.get("sync")
    if not s:
        return line
    buses = ((stats.get("sinks") or {}).get("robot") or {}).get("buses") or {}
    due = [b["due_error_ms"] for b in buses.values() if (b.get("due_error_ms") or {}).get("p50") is not None]
    if due:
        worst = max(due, key=lambda d: d["p99"])
        line += (
            f"; sound -> bus write = L {_fmt(s.get('playback_delay_ms'), ' ms', 0)} + p50 "
            f"{_fmt(worst['p50'], ' ms')} / p99 {_fmt(worst['p99'], ' ms')}"
        )
    return line


def sync_line(stats: dict) -> str:
    """The summary's constant-latency line (the stats of ``speechact.driver.sync``)."""
    s = stats.get("sync")
    if not s:
        return "sync         off (frames presented as they come)"
    line = f"sync         playback delay {_fmt(s.get('playback_delay_ms'), ' ms', 0)}"
    if "release" in s:
        rel = s["release"]
        p99 = _fmt(rel["release_jitter_ms"].get("p99"), " ms")
        line += f", {rel['late_frames']} late frames, release jitter p99 {p99}"
    play = s.get("playback")
    line += ", speech played" if play is not None else ", speech not played"
    return line


def run(args) -> int:
    """``speechact demo``: the exit status as for ``stream``. Raises ``InputError`` for bad
    options, a bad ``--audio`` or a viewer port that cannot be opened."""
    from speechact.driver.audio import open_audio_source
    from speechact.driver.engine_source import EngineSource
    from speechact.driver.sinks.recorder import NpzRecorder
    from speechact.driver.sinks.robot import make_robot_sink
    from speechact.driver.stream import exit_status, run_stream
    from speechact.model.runtime import MotionEngine, open_runner

    if args.seconds is not None and args.seconds <= 0:
        raise InputError(f"--seconds must be > 0, got {args.seconds}")
    audio_spec = args.audio or str(bundled_speech())
    runner = open_runner(Path(args.model) if args.model else None, threads=1)
    engine = MotionEngine(runner, expressiveness=args.expressiveness)
    audio = open_audio_source(audio_spec, BLOCK_MS, realtime=not args.fast)
    cleanup = None
    try:
        record = Path(args.record).resolve()
        sinks: list = [NpzRecorder(record)]
        robot, cleanup = make_robot_sink(bundled_robot(), bus_spec="mock")
        sinks.append(robot)
        if not args.no_viewer:
            from speechact.driver.sinks.avatar import VIEWER_DIR
            from speechact.driver.sinks.ws import WebSocketSink

            port = args.port
            if port is None:
                # 0: the sink picks a free port and prints it
                port = DEFAULT_PORT if _free(DEFAULT_PORT) else 0
            viewer = WebSocketSink(
                "127.0.0.1",
                port,
                name="viewer",
                option="--port",  # the demo's own option: errors (port in use) name it
                static_dir=VIEWER_DIR,
                robot_sinks=[robot],
            )
            sinks.append(viewer)
        session = sync.session_from_args(
            args,
            engine,
            block_ms=BLOCK_MS,
            paced=not args.fast,
            released=sinks[2:],  # the viewer: presented at due_s; the recorder and robot take frames at once
            play_auto=True,
        )
    except BaseException:  # nothing has streamed: close what was opened, in reverse
        if cleanup is not None:
            cleanup()
        audio.close()
        raise
    source = EngineSource(audio if session is None else session.tap(audio), engine)
    print(f"speech: {audio_spec}", file=sys.stderr)
    meta = runner.meta
    where = getattr(runner, "model_dir", None) or "bundled"
    print(
        f"model:  {where} ({meta.num_codes} codes, w_m {meta.w_m}, {meta.num_points} hybrid points, "
        f"speakers {', '.join(meta.speaker_names)}, {meta.weights_dtype} weights)",
        file=sys.stderr,
    )
    print(f"robot:  {bundled_robot().name} on the simulated Dynamixel bus", file=sys.stderr)
    try:
        stats = run_stream(
            source,
            sinks,
            duration_s=args.seconds,
            status_every_s=None if args.quiet else 0.5,
            stats_json=args.stats_json,
            sync=session,
        )
    finally:
        cleanup()
    print("\n".join(summary_lines(stats, sinks[0].written or "nothing recorded")))  # sinks[0]: the recorder
    return exit_status(stats)
