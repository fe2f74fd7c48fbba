"""`speechact export`: a training run's checkpoints -> ONNX streaming graphs + model.json."""

from __future__ import annotations

import argparse

DESCRIPTION = """\
Export a trained run folder (vqvae.pt, translator.pt, face.pt from `speechact train`) to a model
directory that the live runtime reads without torch:

  translator_step.onnx   one retention step: MFCC window + speaker + previous code + state
                         -> codebook logits + new state
  decoder_step.onnx      causal VQ decoder: codes + cache -> w_m frames of hybrid points per code
  gp.onnx                G_P: hybrid points -> SMPL-X poses (165) + trans (3)
  face_step.onnx         causal face generator: MFCC frames + speaker + cache -> jaw + expressions
  model.json             sizes, w_m, MFCC settings, speakers, point set, body model, state and
                         cache shapes, rotary settings, export format version, file hashes

The checkpoints are checked to belong together (codebook hash, w_m, MFCC settings, speakers).
The directory is written atomically and checked before it is put in place: every graph loads in
onnxruntime and a synthetic clip through it matches torch (fp32: to 1e-3). An existing model
directory at OUT is replaced; any other non-empty folder there is left alone (error).
"""

EPILOG = """\
examples:
  speechact export --checkpoint runs/small --out models/small
  speechact export --checkpoint runs/small --out models/small-fp16 --fp16
  speechact generate talk.wav -o talk.npz --model models/small
"""


def register(sub) -> None:
    """Add the ``export`` subcommand to ``sub`` (argparse subparsers); its ``func`` is ``run``."""
    p = sub.add_parser(
        "export",
        help="export a trained checkpoint to ONNX streaming graphs",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--checkpoint", required=True, metavar="DIR", help="run folder of `speechact train --out`")
    p.add_argument("--out", required=True, metavar="DIR", help="model directory to write")
    p.add_argument(
        "--fp16",
        action="store_true",
        help="store weight matrices as float16 (half the size; arithmetic stays float32)",
    )
    p.add_argument(
        "--hold-bias",
        type=float,
        metavar="B",
        help="write a code hold into model.json as the model's default decoding (the bundled model: "
        "6; see `speechact stream --help`)",
    )
    p.add_argument(
        "--hold-repeats", type=int, metavar="N", help="with --hold-bias: at most N repeats (default 2)"
    )
    p.add_argument("--no-verify", action="store_true", help="skip the onnxruntime-vs-torch check")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    """``speechact export``: export, check and put the model directory in place, print the sizes;
    0 when done. Raises ``InputError`` for bad options or checkpoints that do not belong together."""
    from speechact.errors import InputError
    from speechact.model.export import export_model
    from speechact.model.runtime import CodeHold, hold_override

    if args.hold_repeats is not None and args.hold_bias is None:
        raise InputError("--hold-repeats needs --hold-bias")
    hold = hold_override(CodeHold(), args.hold_bias, args.hold_repeats)
    summary = export_model(
        args.checkpoint,
        args.out,
        fp16=args.fp16,
        verify=not args.no_verify,
        progress=not args.quiet,
        hold=hold,
    )
    for name, size in summary["bytes"].items():
        print(f"  {name:16s} {size / 1e6:8.2f} MB")
    print(
        f"model: {summary['out']} ({summary['total_bytes'] / 1e6:.2f} MB, {summary['weights_dtype']} weights)"
    )
    if summary["verify_max_abs_diff"] is not None:
        print(f"check: onnxruntime vs torch, max abs difference {summary['verify_max_abs_diff']:.2e}")
    return 0
