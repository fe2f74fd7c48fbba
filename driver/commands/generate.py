"""`speechact generate`: a whole audio file -> SMPL-X motion (BEAT2-layout .npz, or .bvh)."""

from __future__ import annotations

import argparse
from pathlib import Path

from speechact.driver.commands.options import add_expressiveness_argument, add_hold_arguments, hold_from_args
from speechact.errors import InputError

# Audio block pushed into the engine per step. The motion does not depend on it (the engine's
# output is the same for any block size); 1 s keeps the per-block overhead negligible.
READ_BLOCK_MS = 1000.0
BAR_FORMAT = "{l_bar}{bar}| {n:.0f}/{total:.0f} s audio [{elapsed}<{remaining}]"

DESCRIPTION = """\
Turn a whole audio file into whole-body SMPL-X motion at 30 fps with an exported model.

AUDIO is any file libsndfile decodes (wav, flac, ogg, ...); stereo is averaged and other rates
are resampled to 16 kHz. The output has one frame per 1/30 s of audio:
  OUT.npz   BEAT2 layout: poses (T, 165) axis-angle, trans (T, 3), expressions (T, 100),
            betas (300,) zeros, mocap_frame_rate = 30
  OUT.bvh   BVH of the same motion (SMPL-X skeleton, cm, degrees)
Any length: the audio is read and the motion written in blocks, so memory stays flat. The file
is written atomically: on any error (or Ctrl-C) nothing is left behind.

Decoding: --temperature 0 (the default) takes the most likely code of every 133 ms window;
above 0 it samples, reproducibly for a given --seed. The result equals what
`speechact stream --audio AUDIO --fast --record OUT.npz` records with the same settings.
"""

EPILOG = """\
examples (with the bundled model; add --model DIR for one you exported or trained):
  speechact generate talk.wav -o talk.npz
  speechact generate talk.wav -o talk.bvh --speaker scott
  speechact generate talk.wav -o take2.npz --temperature 0.8 --seed 2
"""


def register(sub) -> None:
    """Add the ``generate`` subcommand to ``sub`` (argparse subparsers); its ``func`` is ``run``."""
    p = sub.add_parser(
        "generate",
        help="turn a whole audio file into SMPL-X motion (BEAT2-layout .npz or .bvh)",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("audio", metavar="AUDIO", help="speech audio file")
    p.add_argument("-o", "--out", required=True, metavar="OUT.npz|OUT.bvh", help="where to write the motion")
    p.add_argument(
        "--model",
        metavar="DIR",
        help="exported model directory (default: the bundled model); a training run folder "
        "(vqvae.pt, translator.pt, face.pt) also works, through torch",
    )
    p.add_argument("--speaker", help="speaker name from the model's metadata (default: its first speaker)")
    p.add_argument("--seed", type=int, default=0, help="sampling seed (default 0)")
    p.add_argument("--temperature", type=float, default=0.0, help="0 = argmax decoding (default)")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads (default 1)")
    add_hold_arguments(p)
    add_expressiveness_argument(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    """``speechact generate``: write the motion of ``AUDIO`` to ``-o``; 0 when written. Raises
    ``InputError`` for a bad output name, audio file or model (nothing is left behind)."""
    import soundfile as sf

    from speechact.driver.audio import FileAudioSource
    from speechact.model.body.layout import MOTION_FPS
    from speechact.model.runtime import MotionEngine, open_runner

    out = Path(args.out)
    kind = out.suffix.lower()
    if kind not in (".npz", ".bvh"):
        raise InputError(f"-o {out}: the output must end in .npz (BEAT2 layout) or .bvh, got {out.suffix!r}")
    if out.is_dir():
        raise InputError(f"-o {out}: is a directory")
    if args.threads < 1:
        raise InputError(f"--threads must be >= 1, got {args.threads}")
    audio = FileAudioSource(args.audio, READ_BLOCK_MS, realtime=False)
    try:
        runner = open_runner(Path(args.model) if args.model else None, threads=args.threads)
        engine = MotionEngine(
            runner,
            speaker=args.speaker,
            temperature=args.temperature,
            seed=args.seed,
            expressiveness=args.expressiveness,
            hold=hold_from_args(args, runner.meta),
        )
        total_s = sf.info(str(args.audio)).duration
        frames = generate_to_file(audio, engine, out, total_s=total_s, progress=not args.quiet)
    finally:
        audio.close()
    print(f"wrote {out}: {frames} frames ({frames / MOTION_FPS:.2f} s at {MOTION_FPS} fps)")
    return 0


def generate_to_file(
    audio, engine, out: Path, *, total_s: float | None = None, progress: bool = False
) -> int:
    """Push ``audio.blocks()`` through ``engine`` into a recorder for ``out`` (.npz or .bvh):
    the frames ``stream --fast --record OUT`` records, written in blocks. Returns the frame
    count. ``total_s``: the audio's length, for the progress bar. On any error (or Ctrl-C)
    nothing is written and ``out`` is left as it was."""
    from speechact.model.body.layout import MOTION_FPS
    from speechact.model.features import SAMPLE_RATE_HZ

    recorder = _recorder_for(out)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total_s, desc="generate", unit="s", leave=False, bar_format=BAR_FORMAT)
    recorder.open()
    samples = 0
    try:
        for block, _ in audio.blocks():
            samples += block.shape[0]
            for frame in engine.push(block):
                recorder.write(frame)
            if bar is not None:
                bar.update(block.shape[0] / SAMPLE_RATE_HZ)
        for frame in engine.flush():
            recorder.write(frame)
        if recorder.frames == 0:
            need = SAMPLE_RATE_HZ // MOTION_FPS + 1
            raise InputError(
                f"{audio.path}: {samples} samples is shorter than one motion frame "
                f"({need} samples at {SAMPLE_RATE_HZ} Hz)"
            )
    except BaseException:
        recorder.discard()
        raise
    finally:
        if bar is not None:
            bar.close()
    recorder.close()
    return recorder.frames


def _recorder_for(out: Path):
    if out.suffix.lower() == ".bvh":
        from speechact.driver.sinks.bvh import BvhRecorder

        return BvhRecorder(out)
    from speechact.driver.sinks.recorder import NpzRecorder

    return NpzRecorder(out)
