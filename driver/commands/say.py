"""``speechact say "TEXT"``: text to speech -> model -> sinks, played in sync (issue #12; not built yet)."""

from __future__ import annotations

from speechact.model.errors import NotBuiltError


def register(sub) -> None:
    p = sub.add_parser("say", help="speak TEXT and move to it (not built yet)")
    p.add_argument("text", nargs="?", help="text to speak (default: lines from stdin)")
    p.set_defaults(func=run)


def run(args) -> int:
    raise NotBuiltError("text to speech is issue #12's work")
