"""``speechact devices``: list audio input and output devices (issue #12; not built yet)."""

from __future__ import annotations

from speechact.model.errors import NotBuiltError


def register(sub) -> None:
    p = sub.add_parser("devices", help="list audio input and output devices (not built yet)")
    p.set_defaults(func=run)


def run(args) -> int:
    raise NotBuiltError("listing audio devices is issue #12's work")
