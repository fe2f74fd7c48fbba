"""Command-line options shared by several commands (kept light: no model or runtime imports)."""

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
