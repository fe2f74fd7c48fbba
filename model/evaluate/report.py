"""The report's outputs: the printed table, JSON-able values, and the plots."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from speechact.model import metrics
from speechact.model.evaluate.believable import MOTION_KEYS
from speechact.model.evaluate.clip import HAND_KEYS, METRIC_KEYS, ROWS
from speechact.model.fileio import atomic_path


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _table(report: dict, heads: list[str], keys: Sequence[str]) -> list[str]:
    body = [[k] + [_fmt(report["rows"][k].get(m)) for m in keys] for k in ROWS if k in report["rows"]]
    widths = [max(len(r[i]) for r in [heads] + body) for i in range(len(heads))]
    return [
        "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
        for r in [heads] + body
    ]


def format_table(report: dict) -> str:
    """The report's rows as fixed-width text tables (the paper's metrics, then the believable-motion
    measures of issue #11), with the units and windows underneath."""
    face = report["face"]
    heads = ["", "FID_k", "BeatAlign", "Div-in m", "Div-out m", "LD", "LVD"]
    lines = _table(report, heads, METRIC_KEYS)
    if any("fid_lk" in r for r in report["rows"].values()):
        motion_heads = ["", "FID_lk", "speech m/s", "idle m/s", "idle/speech", "wrist acc/real"]
        motion_heads += ["boundary acc", "freeze s"]
        lines.append("")
        lines.extend(_table(report, motion_heads, MOTION_KEYS))
        lines.append(
            "speeds: head + elbows + wrists summed; idle after "
            f"{report['constants']['settle_s']} s of settling; speech by {report['speech']['detector']}; "
            f"freeze: speech frames below {report['constants']['freeze_speed_m_s']} m/s; "
            "boundary acc: at code-window boundaries / inside"
        )
    if any("fid_k_hands" in r for r in report["rows"].values()):
        lines.append("")
        lines.extend(_table(report, ["", "FID_k hands", "hand err mm", "hand m/s"], HAND_KEYS))
        lines.append("hands: the 30 finger joints relative to their wrist")
    c = report["constants"]
    lines.append(f"face: {face['space']}; LD in {face['ld_unit']}, LVD in {face['lvd_unit']}")
    lines.append(f"windows: {report['windows']}")
    lines.append(
        f"BeatAlign sigma {c['beat_sigma_s']} s; body model {report['body_model']}, translation removed"
    )
    if "random_codes" in report["rows"]:
        lines.append(f"random_codes: {report['rows']['random_codes']['source']}")
    for n in report.get("notes", []):
        lines.append(f"note: {n}")
    return "\n".join(lines)


def to_jsonable(obj):
    """Floats that are NaN/inf become None; NumPy scalars and arrays become Python values."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def write_plots(plot: dict, out_dir: str | Path) -> list[Path]:
    """``beats.png`` (upper-body speed curve, audio onsets, motion beats) and ``kinetic.png``
    (distributions of the kinetic features, real vs generated). Agg canvas, atomic writes."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    colors = {"generated": "tab:orange", "ground_truth": "tab:blue"}

    fig = Figure(figsize=(12, 4.5), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    top = 1.0
    for k, curve in plot["curves"].items():
        tt = np.arange(curve.shape[0]) / metrics.MOTION_FPS
        ax.plot(tt, curve, color=colors[k], lw=1.2, label=f"{k}: upper-body speed / mean")
        beats = plot["beats"][k]
        idx = np.clip(np.round(beats * metrics.MOTION_FPS).astype(int), 0, max(0, curve.shape[0] - 1))
        ax.plot(
            beats, curve[idx] if curve.size else beats, "v", color=colors[k], ms=7, label=f"{k}: motion beats"
        )
        top = max(top, float(curve.max()) if curve.size else 1.0)
    onsets = plot["onsets_s"] if plot["onsets_s"] is not None else np.zeros(0)
    for i, o in enumerate(onsets):
        ax.axvline(o, color="0.6", lw=0.6, ls="--", label="audio onsets" if i == 0 else None)
    ax.axhline(metrics.MOTION_BEAT_MIN_REL_SPEED, color="0.3", lw=0.6, ls=":", label="beat threshold")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("speed / clip mean speed")
    ax.set_ylim(0, top * 1.05)
    ax.set_title(f"BeatAlign: audio onsets vs motion beats (sigma {metrics.BEAT_SIGMA_S} s)")
    ax.legend(loc="upper right", fontsize=8, ncol=2)
    fig.tight_layout()
    with atomic_path(out_dir / "beats.png") as tmp:
        fig.savefig(tmp, format="png")
    written.append(out_dir / "beats.png")

    feats = plot["features"]
    fig = Figure(figsize=(12, 4), dpi=100)
    FigureCanvasAgg(fig)
    names = ("KE_h, (m/s)^2", "KE_v, (m/s)^2", "EE, m/s^2")
    for c, name in enumerate(names):
        ax = fig.add_subplot(1, 3, c + 1)
        # log10 of each joint's feature in each window/clip; exact zeros (a joint that never moves,
        # such as the pelvis with the translation removed) are left out
        vals = {}
        for k, v in feats.items():
            # v (windows, joints * 3) -> (windows, joints, 3) -> feature c of every joint, flat
            x = v.reshape(v.shape[0], -1, 3)[:, :, c].reshape(-1) if v.size else np.zeros(0)
            vals[k] = np.log10(x[x > 0])
        allv = np.concatenate(list(vals.values())) if vals else np.zeros(0)
        if allv.size:
            lo, hi = float(allv.min()), float(allv.max())
            bins = np.linspace(lo, hi if hi > lo else lo + 1.0, 40)
            for k, v in vals.items():
                ax.hist(v, bins=bins, histtype="step", lw=1.4, color=colors[k], label=k, density=True)
        ax.set_title(name)
        ax.set_xlabel("log10 value (every joint and window)")
        if c == 0:
            ax.set_ylabel("density")
            ax.legend(fontsize=8)
    fig.suptitle("kinetic features: real vs generated")
    fig.tight_layout()
    with atomic_path(out_dir / "kinetic.png") as tmp:
        fig.savefig(tmp, format="png")
    written.append(out_dir / "kinetic.png")
    return written
