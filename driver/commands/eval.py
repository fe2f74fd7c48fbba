"""`speechact eval`: evaluate generated motion: FID_k, BeatAlign, Div-in, Div-out, LD, LVD."""

from __future__ import annotations

import argparse
from pathlib import Path

from speechact.driver.commands.options import add_hold_arguments, hold_from_args
from speechact.errors import InputError

DESCRIPTION = """\
Score generated motion the way the SpeechAct paper does, next to the ground truth (the floor)
and two baselines (one mean pose held still; random codebook codes, or when no model is given
the named substitute "gt_segments_shuffled"), print a table and write a JSON report.

Three ways to run it:

  one recording:  speechact eval --pred gen.npz --audio speech.wav [--gt real.npz]
      FID_k and Div-out use fixed windows of the clip (--window-s every --hop-s for FID_k;
      non-overlapping --window-s for Div-out); Div-in uses 10 s pieces; BeatAlign, LD, LVD the
      whole clip. Without --gt only BeatAlign, Div-in and Div-out can be computed.
  a model:        speechact eval --model DIR --data BEAT2_DIR
      generates for every 10 s clip of the test split (through speechact.model.runtime) and
      scores the clips against their ground truth.
  a model, one audio file:  speechact eval --model DIR --audio speech.wav [--gt real.npz]
      [--noise-test] [--real take.npz|BEAT2_DIR ...]
      generates for the audio and scores it as one recording; --noise-test first builds the
      room-noise clip from the speech (stretches of digital silence, pink noise at -60 and
      -50 dBFS, mains hum, keyboard clicks between its pieces), --real gives real motion to
      compare with (a folder: its train split) instead of --gt, e.g. for unseen speech.

Metrics (constants in the report under "constants"):
  FID_k      Frechet distance of kinetic features (per joint: horizontal and vertical kinetic
             energy, energy expenditure; 30 fps, +-2 frame window), z-scored by the real set
  BeatAlign  mean over audio onsets (librosa, 16 kHz, hop 512) of exp(-d^2 / 2 sigma^2), d =
             distance to the nearest motion beat (upper-body speed minima), sigma 0.3 s
  Div-in     mean joint distance (m) between frames of one clip
  Div-out    mean joint distance (m) between clips for different audio
  LD / LVD   face distance / velocity difference: SMPL-X jaw-line + lip landmarks when --smplx
             is given (mm, mm/s), else jaw + expression parameters (the report says which)
Believable motion (speeds summed over the head, both elbows and both wrists; speech vs
non-speech by the Silero voice-activity detector, probability >= 0.5 per frame):
  FID_lk       Frechet distance of log-kinetic features (per joint: log of mean horizontal and
               vertical kinetic energy and of mean |acceleration| x speed, + 0.01) of 2 s
               windows every 0.5 s, z-scored by the real set (--gt, or --real when given)
  speech m/s   mean speed in speech; idle m/s: in non-speech after 1 s of settling
  idle/speech  their ratio (the issue's goal: <= 1/3, idle >= 0.015 m/s, speech >= 0.7 m/s)
  wrist acc    mean wrist acceleration / the real motion's
  boundary acc acceleration at code-window boundaries (every 4 frames) / inside windows
  freeze s     longest run of speech frames with summed speed below 0.015 m/s
Body metrics use the joints without the root translation (speakers walk about the stage).
"""

EPILOG = """\
examples:
  speechact eval --pred gen.npz --audio talk.wav --gt talk.npz --out report.json --plots plots/
  speechact eval --pred gen.npz --audio talk.wav --gt talk.npz --smplx SMPLX_NEUTRAL_2020.npz
  speechact eval --model models/speechact --data data/beat2 --out report.json
  speechact eval --model models/speechact --audio talk.wav --noise-test --real take1.npz
"""


def register(sub) -> None:
    """Add the ``eval`` subcommand to ``sub`` (argparse subparsers); its ``func`` is ``run``."""
    p = sub.add_parser(
        "eval",
        help="evaluate generated motion: FID_k, BeatAlign, Div-in, Div-out, LD, LVD",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    one = p.add_argument_group("one recording")
    one.add_argument(
        "--pred", metavar="X.npz", help="generated motion, BEAT2 layout (poses, trans, expressions)"
    )
    one.add_argument("--audio", metavar="X.wav", help="the speech the motion was generated for")
    one.add_argument("--gt", metavar="Y.npz", help="ground-truth motion for the same audio")
    one.add_argument("--window-s", type=float, default=2.0, help="FID_k / Div-out window (default 2.0 s)")
    one.add_argument("--hop-s", type=float, default=0.5, help="FID_k window hop (default 0.5 s)")
    ds = p.add_argument_group("a model on a data set")
    ds.add_argument(
        "--model",
        metavar="DIR",
        help="exported model directory (with --data; with --pred: "
        "random codes through its decoder for the random-codes baseline)",
    )
    ds.add_argument("--data", metavar="DIR", help="BEAT2 folder; its test split is generated and scored")
    ds.add_argument("--clip-s", type=float, default=10.0, help="clip length for --data (default 10 s)")
    ds.add_argument("--max-clips", type=int, metavar="N", help="score only the first N clips")
    ds.add_argument("--speaker", help="speaker name passed to the model")
    ds.add_argument("--temperature", type=float, default=0.0, help="sampling temperature (0 = argmax)")
    add_hold_arguments(ds)
    ds.add_argument(
        "--no-idle",
        action="store_true",
        help="with --model: the model's own motion, without the runtime's idle stage in non-speech",
    )
    ds.add_argument(
        "--noise-test",
        action="store_true",
        help="with --model --audio: score the room-noise clip built from the speech instead",
    )
    ds.add_argument(
        "--real",
        metavar="Y.npz|DIR",
        action="append",
        help="real motion for FID_lk and the wrist acceleration ratio: a BEAT2-layout .npz, or a BEAT2 "
        "folder (its train split); repeatable (default: the ground truth)",
    )
    o = p.add_argument_group("common")
    o.add_argument(
        "--smplx",
        metavar="SMPLX.npz",
        help="official SMPL-X 2020 model file: LD/LVD on its "
        "jaw-line and lip landmarks (default: on the jaw + expression parameters)",
    )
    o.add_argument(
        "--seed", type=int, default=0, help="seed for the random baselines and sampling (default 0)"
    )
    o.add_argument("--out", metavar="REPORT.json", help="write the report here (atomically)")
    o.add_argument("--plots", metavar="DIR", help="write beats.png and kinetic.png here")
    o.add_argument("--quiet", action="store_true", help="no table, no progress bar")
    p.set_defaults(func=run)


def _load_models(args):
    from speechact.model.body.models import SmplxFileBody, load_body_model
    from speechact.model.metrics import SmplxFaceLandmarks

    # Body joints always come from the bundled body, so that reports made with and without the
    # SMPL-X file compare; the file is used for the face landmarks.
    face = SmplxFaceLandmarks(SmplxFileBody(args.smplx)) if args.smplx else None
    return load_body_model(), face


def _check_args(args) -> str:
    if args.model is not None and args.pred is None and args.data is None and args.audio is not None:
        if args.noise_test and args.gt:
            raise InputError("--noise-test changes the audio's timing: it cannot take --gt")
        return "generate"
    if args.noise_test:
        raise InputError("--noise-test needs --model DIR --audio X.wav (and no --pred)")
    if args.data is not None or (args.model is not None and args.pred is None):
        if args.pred or args.audio or args.gt:
            raise InputError("use either --pred/--audio[/--gt] or --model/--data, not both")
        if args.model is None or args.data is None:
            raise InputError("--model DIR and --data DIR go together")
        if args.clip_s <= 0:
            raise InputError(f"--clip-s must be > 0 s, got {args.clip_s}")
        if args.max_clips is not None and args.max_clips < 2:
            raise InputError(f"--max-clips must be >= 2, got {args.max_clips}")
        return "dataset"
    if args.pred is None or args.audio is None:
        raise InputError("give --pred X.npz and --audio X.wav (and --gt Y.npz), or --model DIR --data DIR")
    if args.window_s <= 0 or args.hop_s <= 0:
        raise InputError(f"--window-s and --hop-s must be > 0, got {args.window_s} and {args.hop_s}")
    return "clip"


def _run_clip(args, body, face):
    from speechact.model import evaluate
    from speechact.model.data.motion import check_alignment, load_motion_npz, load_wav_16k

    pred_path, audio_path = Path(args.pred), Path(args.audio)
    pred_d = load_motion_npz(pred_path)
    audio = load_wav_16k(audio_path)
    frames = check_alignment(pred_path, audio_path, pred_d["poses"].shape[0], audio.shape[0])
    gt = None
    if args.gt:
        gt_path = Path(args.gt)
        gt_d = load_motion_npz(gt_path)
        n_gt = gt_d["poses"].shape[0]
        if abs(n_gt - pred_d["poses"].shape[0]) > 30:
            raise InputError(
                f"{gt_path}: {n_gt} frames but {pred_path.name} has {pred_d['poses'].shape[0]}: "
                "prediction and ground truth must cover the same audio (within 1 s)"
            )
        frames = min(frames, n_gt)
        gt = evaluate.Motion.from_dict(gt_d).cut(slice(0, frames))
        pred = evaluate.Motion.from_dict(pred_d, betas=gt_d["betas"]).cut(slice(0, frames))
    else:
        pred = evaluate.Motion.from_dict(pred_d).cut(slice(0, frames))
    if args.model and not Path(args.model).is_dir():
        raise InputError(f"{args.model}: model directory not found")
    random_codes = evaluate.runtime_random_codes(Path(args.model)) if args.model else None
    if args.model and random_codes is None:
        print(
            f"speechact eval: note: {evaluate.RUNTIME_MODULE}.decode_random_codes is not available; "
            "the random-codes row uses the gt_segments_shuffled substitute"
        )
    inputs = {"pred": str(pred_path), "audio": str(audio_path), "gt": args.gt, "seed": args.seed}
    return evaluate.evaluate_clip(
        pred,
        audio[: int(round(frames * 16000 / 30))],
        gt,
        body=body,
        face_landmarks=face,
        window_s=args.window_s,
        hop_s=args.hop_s,
        seed=args.seed,
        random_codes=random_codes,
        inputs=inputs,
        reference=_reference(args, body),
    )


def _hold(args, model_dir: Path):
    """The code hold of ``--hold-bias``/``--hold-repeats`` on the model's own; None without them."""
    if args.hold_bias is None and args.hold_repeats is None:
        return None
    from speechact.model.runtime import ModelMeta

    return hold_from_args(args, ModelMeta.load(model_dir))


def _reference(args, body):
    """The --real files as a RealReference (None without --real)."""
    from speechact.model import evaluate

    if not args.real:
        return None
    return evaluate.load_real_reference(args.real, body)


def _run_generate(args, body, face):
    """--model DIR --audio X.wav: generate through the runtime, then score as one recording."""
    import numpy as np

    from speechact.model import evaluate
    from speechact.model.data.motion import load_motion_npz, load_wav_16k

    model, audio_path = Path(args.model), Path(args.audio)
    if not model.is_dir():
        raise InputError(f"{model}: model directory not found")
    audio = load_wav_16k(audio_path)
    parts = None
    if args.noise_test:
        audio, parts = evaluate.room_noise_clip(audio, seed=args.seed)
    gt_d = load_motion_npz(Path(args.gt)) if args.gt else None
    betas = gt_d["betas"] if gt_d is not None else np.zeros(10)
    hold = _hold(args, model)
    d = evaluate.runtime_generate(
        model,
        audio,
        speaker=args.speaker,
        seed=args.seed,
        temperature=args.temperature,
        idle=not args.no_idle,
        hold=hold,
    )
    pred = evaluate.generated_motion(d, betas, f"the model in {model}")
    frames = pred.frames
    gt = None
    if gt_d is not None:
        n_gt = gt_d["poses"].shape[0]
        if abs(n_gt - frames) > 30:
            raise InputError(
                f"{args.gt}: {n_gt} frames but {audio_path.name} gives {frames}: the ground truth "
                "must cover the same audio (within 1 s)"
            )
        frames = min(frames, n_gt)
        gt = evaluate.Motion.from_dict(gt_d).cut(slice(0, frames))
        pred = pred.cut(slice(0, frames))
    inputs = {
        "model": str(model),
        "audio": str(audio_path),
        "gt": args.gt,
        "real": args.real,
        "noise_test": bool(args.noise_test),
        "idle": not args.no_idle,
        "seed": args.seed,
        "temperature": args.temperature,
        "hold": None if hold is None else {"bias": hold.bias, "repeats": hold.repeats},
    }
    report, plot = evaluate.evaluate_clip(
        pred,
        audio[: int(round(frames * 16000 / 30))],
        gt,
        body=body,
        face_landmarks=face,
        window_s=args.window_s,
        hop_s=args.hop_s,
        seed=args.seed,
        random_codes=evaluate.runtime_random_codes(model),
        inputs=inputs,
        reference=_reference(args, body),
    )
    if parts is not None:
        report["noise_test"] = evaluate.noise_test_speeds(evaluate.joints_of(body, pred), parts)
    return report, plot


# BeatAlign's onset detection is librosa's; it comes with the `eval` extra, not the base install.
EVAL_EXTRA_HINT = (
    "speechact eval needs librosa (the 'eval' extra): in the speechact checkout run "
    "pip install '.[eval]' (with the quick start's venv: .venv/bin/pip install '.[eval]')"
)


def _check_eval_extra() -> None:
    import importlib.util

    try:
        found = importlib.util.find_spec("librosa") is not None
    except (ImportError, ValueError):
        found = False
    if not found:
        raise InputError(EVAL_EXTRA_HINT)


def run(args) -> int:
    """``speechact eval``: score, print the table, write the report and plots; 0 when done.
    Raises ``InputError`` for a bad combination of options, missing files or a missing extra."""
    from speechact.model import evaluate
    from speechact.model.fileio import atomic_write_json

    mode = _check_args(args)
    _check_eval_extra()
    body, face = _load_models(args)
    if mode == "dataset":
        report, plot = evaluate.evaluate_dataset(
            args.data,
            model_dir=args.model,
            body=body,
            face_landmarks=face,
            clip_s=args.clip_s,
            max_clips=args.max_clips,
            speaker=args.speaker,
            seed=args.seed,
            temperature=args.temperature,
            progress=not args.quiet,
            reference=_reference(args, body),
            idle=not args.no_idle,
            hold=_hold(args, Path(args.model)) if args.model else None,
        )
    elif mode == "generate":
        report, plot = _run_generate(args, body, face)
    else:
        report, plot = _run_clip(args, body, face)
    report = evaluate.to_jsonable(report)
    if not args.quiet:
        print(evaluate.format_table(report))
    if args.out:
        atomic_write_json(args.out, report)
        print(f"report: {args.out}")
    if args.plots:
        for path in evaluate.write_plots(plot, args.plots):
            print(f"plot: {path}")
    return 0
