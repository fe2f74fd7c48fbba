"""``speechact devices``: list the audio input and output devices PortAudio finds."""

from __future__ import annotations

import argparse
import json
import sys

DESCRIPTION = """\
List the audio devices PortAudio (through sounddevice) finds: index, name, host API, channels,
default sample rate, and which are the defaults (*). Pick a microphone with
`--audio mic:NAME` or `--audio mic:INDEX` and a loudspeaker with `--play-device NAME|INDEX`;
NAME is any case-insensitive part of the name that matches one device only.
"""

EXAMPLES = """\
examples:
  speechact devices                         inputs and outputs
  speechact devices --json                  the same as JSON (for scripts)
  speechact stream --audio mic:ReSpeaker --robot R.yaml --bus mock    a USB mic array by name
"""


def register(sub) -> None:
    """Add the ``devices`` subcommand to ``sub`` (argparse subparsers); its ``func`` is ``run``."""
    p = sub.add_parser(
        "devices",
        help="list audio input and output devices",
        description=DESCRIPTION,
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=run)


def list_devices() -> dict:
    """{"input": [...], "output": [...]} with one dict per device (index, name, host_api,
    max_input_channels, max_output_channels, default_samplerate, default)."""
    from speechact.driver.audio import import_sounddevice

    sd = import_sounddevice("devices")
    devices = sd.query_devices()
    apis = sd.query_hostapis()
    try:
        default_in, default_out = (int(i) for i in sd.default.device)
    except (TypeError, ValueError):
        default_in = default_out = -1
    out: dict = {"input": [], "output": []}
    for i, d in enumerate(devices):
        row = {
            "index": i,
            "name": d["name"],
            "host_api": apis[d["hostapi"]]["name"] if 0 <= d["hostapi"] < len(apis) else "?",
            "max_input_channels": int(d["max_input_channels"]),
            "max_output_channels": int(d["max_output_channels"]),
            "default_samplerate": float(d["default_samplerate"]),
        }
        if row["max_input_channels"] > 0:
            out["input"].append({**row, "default": i == default_in})
        if row["max_output_channels"] > 0:
            out["output"].append({**row, "default": i == default_out})
    return out


def _table(kind: str, rows: list[dict]) -> list[str]:
    lines = [f"{kind} devices:"]
    if not rows:
        return lines + ["  (none)"]
    width = max(len(r["name"]) for r in rows)
    ch = "max_input_channels" if kind == "input" else "max_output_channels"
    for r in rows:
        mark = "*" if r["default"] else " "
        lines.append(
            f"  {mark} {r['index']:>3}  {r['name']:<{width}}  {r['host_api']:<12} "
            f"{r[ch]:>3} ch  {r['default_samplerate']:>7.0f} Hz"
        )
    return lines


def run(args) -> int:
    """``speechact devices``: print the table (or ``--json``); 1 when PortAudio finds no device."""
    found = list_devices()
    none = not found["input"] and not found["output"]
    if args.json:
        print(json.dumps(found, indent=2))
    else:
        print("\n".join(_table("input", found["input"]) + _table("output", found["output"])))
        if not none:
            print(
                "* = default. --audio mic:NAME|INDEX picks the microphone, "
                "--play-device NAME|INDEX the output."
            )
    if none:
        print(
            "speechact devices: PortAudio finds no audio devices (no sound card, or no access to it: "
            "check that your user is in the 'audio' group, or that PulseAudio/PipeWire runs)",
            file=sys.stderr,
        )
        return 1
    return 0
