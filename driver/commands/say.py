"""``speechact say "TEXT"``: text to speech -> the model -> robot and avatar sinks, the speech
played in sync (issue #12 item 3)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from speechact.driver import sync
from speechact.driver.commands.options import add_duration_argument, add_model_arguments, hold_from_args
from speechact.driver.sinks import avatar, robot
from speechact.errors import InputError

DESCRIPTION = """\
Speak TEXT and move to it: text to speech (espeak-ng, or a Piper voice you downloaded) ->
SpeechAct -> robots and avatars, paced in real time, with the speech played on the output device
delayed by the pipeline's latency L, so that voice, avatar and robot arrive together.

Without TEXT, lines are read from stdin and spoken one after another as they come (a chatbot's
replies): between lines the stream goes on in silence and the body idles. The stream ends when
stdin closes and the last line has been spoken.
"""

EXAMPLES = """\
examples:
  speechact say "Hello, I am a robot." --robot config/robots/dxl_upper_body.yaml --bus mock
  speechact say "Hello." --viewer 8080            watch it in the browser
  my_chatbot | speechact say --vmc                 each reply spoken and acted in a VTuber app
  speechact say "Hi." --voice en_US-lessac-medium.onnx --stats-json s.json
  speechact say "Hi." --fast --record hi.npz --no-play   motion only, as fast as it computes
"""


def register(sub) -> None:
    """Add the ``say`` subcommand to ``sub`` (argparse subparsers); its ``func`` is ``run``."""
    p = sub.add_parser(
        "say",
        help="speak TEXT (or lines from stdin) and move to it, in sync",
        description=DESCRIPTION,
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("text", nargs="?", help="text to speak (default: lines from stdin, one after another)")
    v = p.add_argument_group("voice")
    v.add_argument(
        "--voice",
        metavar="VOICE.onnx",
        help="a Piper voice (VOICE.onnx with VOICE.onnx.json beside it; needs pip install piper-tts); "
        "default: espeak-ng",
    )
    v.add_argument(
        "--espeak-voice",
        default="en-us",
        metavar="NAME",
        help="espeak-ng voice (default en-us; list: espeak-ng --voices)",
    )
    v.add_argument(
        "--words-per-minute", type=int, metavar="WPM", help="espeak-ng speaking rate (default 175)"
    )
    add_model_arguments(p)
    o = p.add_argument_group("output")
    o.add_argument("--block-ms", type=float, default=20.0, help="audio block size (default 20 ms)")
    o.add_argument("--fast", action="store_true", help="do not pace in real time (with --record, no robot)")
    add_duration_argument(o)
    o.add_argument(
        "--record",
        metavar="OUT.npz|OUT.bvh",
        help="write the frames as a BEAT2-layout .npz, or as BVH when the name ends in .bvh",
    )
    o.add_argument("--save-speech", metavar="OUT.wav", help="also write the spoken audio (16 kHz) to a WAV")
    o.add_argument("--stats-json", metavar="PATH", help="write latency/throughput stats as JSON")
    o.add_argument("--quiet", action="store_true", help="no live status line")
    sync.add_arguments(p, play_default="default: on when there is an output device")
    robot.add_arguments(p)
    avatar.add_arguments(p)
    p.set_defaults(func=run)


class _SpeechRecorder:
    """--save-speech: the audio source's blocks, written to a WAV at the end (temp name, rename)."""

    def __init__(self, audio, path: str) -> None:
        self.audio, self.path, self._parts = audio, Path(path), []

    def blocks(self):
        for block, arrival in self.audio.blocks():
            self._parts.append(block)
            yield block, arrival

    def close(self) -> None:
        import numpy as np
        import soundfile as sf

        self.audio.close()
        if self._parts:
            tmp = self.path.with_name(self.path.name + ".partial.wav")
            sf.write(str(tmp), np.concatenate(self._parts), 16000, subtype="PCM_16")
            tmp.replace(self.path)
            self._parts = []

    def stats(self) -> dict:
        return {**self.audio.stats(), "saved": str(self.path)}

    def __getattr__(self, name):
        return getattr(self.audio, name)


def build(args):
    """The say pipeline from the options: (an ``EngineSource`` of the speech, sinks, avatars)."""
    from speechact.driver.commands.stream import build_sinks, check_pacing
    from speechact.driver.engine_source import EngineSource
    from speechact.driver.tts import SpeechSource, open_tts
    from speechact.model.runtime import MotionEngine, open_runner

    check_pacing(args)
    if args.text is not None and not args.text.strip():
        raise InputError("say: the text is empty (give TEXT, or lines on stdin without TEXT)")
    if args.text is None and sys.stdin is None:
        raise InputError("say: no TEXT and no stdin to read lines from")
    if args.save_speech and not str(args.save_speech).lower().endswith(".wav"):
        raise InputError(f"--save-speech {args.save_speech}: expected a .wav path")
    tts = open_tts(args.voice, espeak_voice=args.espeak_voice, words_per_minute=args.words_per_minute)
    runner = open_runner(Path(args.model) if args.model else None)
    engine = MotionEngine(
        runner,
        speaker=args.speaker,
        temperature=args.temperature,
        top_k=args.top_k,
        seed=args.seed,
        expressiveness=args.expressiveness,
        hold=hold_from_args(args, runner.meta),
    )
    if args.text is not None:
        speech = SpeechSource(tts, text=args.text, block_ms=args.block_ms, realtime=not args.fast)
    else:
        speech = SpeechSource(tts, lines=sys.stdin, block_ms=args.block_ms, realtime=not args.fast)
    audio = _SpeechRecorder(speech, args.save_speech) if args.save_speech else speech
    print(f"voice:  {tts.name}", file=sys.stderr)
    source = EngineSource(audio, engine)
    try:
        sinks, avatars = build_sinks(args)
    except BaseException:
        source.close()
        raise
    return source, sinks, avatars


def run(args) -> int:
    """``speechact say``: speak, stream and play at a constant latency; the exit status as for
    ``stream``. Raises ``InputError`` for bad options, a missing voice or model."""
    from speechact.driver.commands.stream import stream_engine

    source, sinks, avatars = build(args)
    return stream_engine(args, source, sinks, avatars, block_ms=args.block_ms, play_auto=True)
