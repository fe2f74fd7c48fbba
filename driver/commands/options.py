"""Command-line options shared by several commands (kept light: no model or runtime imports at
import time)."""

from __future__ import annotations


def add_expressiveness_argument(p) -> None:
    """``--expressiveness X`` for every command that runs the engine (stream, generate, demo)."""
    p.add_argument(
        "--expressiveness",
        type=float,
        default=1.0,
        metavar="X",
        help="gesture size around the idle pose, timing unchanged: 0 = idle only, "
        "0.5 = half-size gestures (small robots), 1 = default, up to 2",
    )


def add_duration_argument(p) -> None:
    """``--duration-s S`` (the old ``--duration S`` kept as an alias) into ``args.duration``."""
    p.add_argument(
        "--duration-s",
        "--duration",  # the old spelling, kept as an alias
        dest="duration",
        type=float,
        metavar="S",
        help="stop after S seconds of stream time",
    )


def add_hold_arguments(p) -> None:
    """``--hold-bias B`` / ``--hold-repeats N``: the code hold (defaults: the model's own)."""
    p.add_argument(
        "--hold-bias",
        type=float,
        metavar="B",
        help="bias toward repeating the previous motion code, in log-probability (0 = off; the "
        "bundled model uses 6): fewer code switches, smoother wrists; default: the model's",
    )
    p.add_argument(
        "--hold-repeats",
        type=int,
        metavar="N",
        help="the hold bias helps a code for at most N repeats in a row (default: the model's, "
        "2 = at most 0.4 s held by the bias)",
    )


def hold_from_args(args, meta):
    """The code hold for a command: the model's (``meta.hold``) with ``--hold-*`` applied."""
    from speechact.model.runtime.decoding import hold_override

    return hold_override(meta.hold, getattr(args, "hold_bias", None), getattr(args, "hold_repeats", None))


def add_model_arguments(p) -> None:
    """The "model" option group of the commands that stream through the engine (stream, say)."""
    m = p.add_argument_group("model")
    m.add_argument("--model", metavar="DIR", help="exported model directory (default: the bundled model)")
    m.add_argument("--speaker", help="speaker name from the model's metadata")
    m.add_argument("--seed", type=int, default=0, help="sampling seed (default 0)")
    m.add_argument("--temperature", type=float, default=0.0, help="0 = argmax decoding (default)")
    m.add_argument("--top-k", type=int, metavar="K", help="sample only among the K most likely codes")
    m.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads (default 1)")
    add_hold_arguments(m)
    add_expressiveness_argument(m)
