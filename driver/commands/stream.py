"""`speechact stream`: live audio (or a recording) through the engine into robot and avatar sinks."""

from __future__ import annotations

import argparse

from speechact.driver import sync
from speechact.driver.commands.options import add_duration_argument, add_model_arguments
from speechact.driver.sinks import avatar, robot
from speechact.errors import InputError

DESCRIPTION = """\
Stream motion to robots and avatars, chunk by chunk.

The source is live audio run through the model (--audio mic | PATH | -), or a BEAT2-layout
recording replayed without a model (--motion REC.npz: the way to dry-run a robot). Files are
paced in real time unless --fast. Every way out (end, Ctrl-C, SIGTERM, an error) leaves robots
at neutral with torque off.

Paced audio runs at a constant latency L (stated at start and in the stats as
playback_delay_ms): the robot and avatar sinks present each frame at its audio time + L, and
--play plays the input audio L late on the output device (with --audio mic: a voice monitor in
sync with the avatar).
"""


def register(sub) -> None:
    """Add the ``stream`` subcommand to ``sub`` (argparse subparsers); its ``func`` is ``run``."""
    p = sub.add_parser(
        "stream",
        help="stream live audio (or a recording) to robots and avatars",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    src = p.add_argument_group("source")
    one = src.add_mutually_exclusive_group(required=True)
    one.add_argument(
        "--audio",
        metavar="mic[:NAME|INDEX]|PATH|-",
        help="the default mic or one by name/index (see `speechact devices`), an audio file, "
        "or - (16 kHz f32 stdin)",
    )
    one.add_argument("--motion", metavar="REC.npz", help="replay a BEAT2-layout recording (no model)")
    src.add_argument(
        "--stdin-format",
        choices=("f32le", "s16le"),
        help="with --audio -: raw 16 kHz mono float32 (f32le, the default) or 16-bit PCM (s16le)",
    )
    src.add_argument("--fast", action="store_true", help="do not pace files in real time")
    src.add_argument("--block-ms", type=float, default=20.0, help="audio block size (default 20 ms)")
    add_duration_argument(src)
    add_model_arguments(p)
    o = p.add_argument_group("output")
    o.add_argument(
        "--record",
        metavar="OUT.npz|OUT.bvh",
        help="write the frames as a BEAT2-layout .npz, or as BVH when the name ends in .bvh",
    )
    o.add_argument("--stats-json", metavar="PATH", help="write latency/throughput stats as JSON")
    o.add_argument("--quiet", action="store_true", help="no live status line")
    sync.add_arguments(p, play_default="default: off")
    robot.add_arguments(p)
    avatar.add_arguments(p)
    p.set_defaults(func=run)


def build_source(args):
    """The frame source: a ``MotionFileSource`` for ``--motion``, else an ``EngineSource`` over
    ``--audio`` (which loads the model). Raises ``InputError`` for a bad file, device or model."""
    if args.motion:
        from speechact.driver.sources import MotionFileSource

        return MotionFileSource(args.motion, realtime=not args.fast)
    from speechact.driver.engine_source import engine_source_from_args

    return engine_source_from_args(args)


def check_pacing(args) -> None:
    """Option checks shared by stream and say."""
    if args.duration is not None and args.duration <= 0:
        raise InputError(f"--duration-s must be > 0 seconds, got {args.duration}")
    if args.fast and getattr(args, "robot", None):
        raise InputError(
            "--fast with --robot: the file would play faster than real time and the robot would chase "
            "it at many times human speed (the safety filter clamps most of it); drop --fast to drive "
            "a robot, or --robot to convert a file quickly"
        )


def build_sinks(args) -> tuple[list, list]:
    """The recorder (first, when --record), robot and avatar sinks; returns (sinks, avatars)."""
    from speechact.driver.sinks.recorder import NpzRecorder

    sinks = []
    if args.record and str(args.record).lower().endswith(".bvh"):
        from speechact.driver.sinks.bvh import BvhRecorder

        sinks.append(BvhRecorder(args.record))
    elif args.record:
        sinks.append(NpzRecorder(args.record))
    robot_sinks = robot.from_args(args)
    sinks += robot_sinks
    avatars = avatar.from_args(args, robot_sinks=robot_sinks)
    return sinks + avatars, avatars


def stream_engine(args, source, sinks: list, avatars: list, *, block_ms: float, play_auto: bool) -> int:
    """Run an ``EngineSource`` into the sinks, at a constant latency when paced; print the end."""

    try:
        session = sync.session_from_args(
            args, source.engine, block_ms=block_ms, paced=not args.fast, released=avatars, play_auto=play_auto
        )
    except BaseException:
        source.close()
        raise
    if session is not None:
        source.audio = session.tap(source.audio)  # arrival times (and --play) from every block
    return finish(args, sinks, _run(args, source, sinks, session))


def _run(args, source, sinks, session) -> dict:
    from speechact.driver.stream import run_stream

    return run_stream(
        source,
        sinks,
        duration_s=args.duration,
        status_every_s=None if args.quiet else 0.5,
        stats_json=args.stats_json,
        sync=session,
    )


def finish(args, sinks: list, stats: dict) -> int:
    """The end of a stream: frames, the recording, the exit status."""
    import sys

    from speechact.driver.stream import exit_status

    print(f"streamed {stats['frames']} frames ({stats['reason']})")
    if args.record:
        recorder = sinks[0]  # the recorder is the first sink; an incomplete one has said where
        if recorder.written is None and recorder.incomplete is None:
            print(f"nothing recorded: no frame arrived; {args.record} not written", file=sys.stderr)
            return 1
        if recorder.written is not None and not recorder.partial:
            print(f"recording: {recorder.written}")
    return exit_status(stats)


def run(args) -> int:
    """``speechact stream``: the exit status (``stream.exit_status``; 1 also when ``--record``
    got no frame). Raises ``InputError`` for bad options (the CLI prints it, status 2)."""
    check_pacing(args)
    if args.threads < 1:
        raise InputError(f"--threads must be >= 1, got {args.threads}")
    if args.motion and (args.play or args.play_device):
        raise InputError("--play plays the input audio: it needs --audio, not --motion")
    source = build_source(args)
    try:
        sinks, avatars = build_sinks(args)
    except BaseException:
        source.close()  # a bad sink option: the microphone (or file) opened above is closed
        raise
    if args.motion:  # a replayed recording has no audio to keep in sync with
        return finish(args, sinks, _run(args, source, sinks, None))
    return stream_engine(args, source, sinks, avatars, block_ms=args.block_ms, play_auto=False)
