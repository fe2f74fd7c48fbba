"""The bus guard: a small second process that turns the servos' torque off if the streaming
process dies without doing it itself (SIGKILL, the OOM killer, a segfault in a native library).

Every orderly way out of ``speechact stream`` eases the robot to neutral and disables torque in
the process itself. A process that is killed outright cannot; the servos' own protections then
decide what happens: a Dynamixel's Bus Watchdog stops it *at its last goal with torque on*
(stiff), an MIT motor's CAN timeout disables it (limp). The guard closes that gap for torque:

- ``Guard.start(targets)`` spawns a Python running this file (see the end) with one line of JSON
  on its stdin (the buses: kind, port/baud, interface/channel or url, the ids) and keeps
  the write end of that pipe. The guard ignores SIGINT and SIGTERM (a Ctrl-C or a service stop
  reaches the whole process group: the stream handles it, and the guard must outlive it).
- ``Guard.release()`` after the stream's own shutdown: writes ``done``; the guard exits quietly.
- ``Guard.fire()``: the stream's own torque-off could not be sent (its link is gone, the device
  may still be there): writes ``fire``; the guard acts at once, its own way (below).
- If the pipe reaches end-of-file without ``done``, the streaming process is gone: the guard
  opens each port (the dead process's handle is closed by the kernel), sends torque-off --
  Dynamixel, Feetech: a broadcast write of Torque Enable = 0 and one write per id, repeated; MIT CAN: the
  exit-mode frame to every motor, repeated; Reachy Mini: over the daemon's HTTP API (below) --
  prints one line per bus on stderr and exits 1.

For servo buses it cannot bring the robot to neutral (no trajectory is safe without knowing
where the servos are): with torque off the joints go limp where they are, like a normal
shutdown's last step. Reachy Mini's daemon knows where the head is and plans its own moves, so
there the guard (standard library only: ``urllib``) reads ``/api/state/full``; if the motors are
on, asks for a minimum-jerk ``/api/move/goto`` to the init pose (the normal shutdown's neutral)
lasting long enough that no axis exceeds its ease speed (at most ``ease['max_s']``, never faster
than the axes' limits), waits for it (bounded); then ``/api/motors/set_mode/disabled`` until
``/api/motors/status`` says ``disabled`` (bounded, repeated). Every request has a timeout.

The guard runs this file (the parent's own copy, whatever ``speechact`` the interpreter has
installed) through ``runpy`` from ``-c``: its folder does not go on ``sys.path`` (it would shadow
modules), as with ``-m``.
"""

from __future__ import annotations

import json
import math
import os
import select
import signal
import subprocess
import sys
import time
from dataclasses import asdict, dataclass

OPEN_RETRY_S = 2.0  # the dead process's port handle may take a moment to be released
ROUNDS = 3
READY = "ready"
FIRE = "fire"
HTTP_TIMEOUT_S = 1.0  # one request to the Reachy Mini daemon
CONFIRM_S = 1.5  # per round: how long to wait for the daemon's "disabled"
MINJERK_PEAK = 1.875  # a minimum-jerk move's peak speed over its mean speed
SERIAL_KINDS = ("dynamixel", "feetech")
REACHY = "reachy-mini"
RUN_FILE = "import runpy, sys; runpy.run_path(sys.argv[1], run_name='__main__')"


@dataclass(frozen=True)
class GuardTarget:
    """One bus for the guard: ``kind`` "dynamixel" / "feetech" (port, baud; Feetech: ``series``),
    "can" (interface, channel) or "reachy-mini" (``url`` of the daemon, ``http://HOST:PORT``; no
    ids; ``ease``: {"m_s", "head_rad_s", "body_rad_s", "antenna_rad_s"} ease speeds,
    {"..._max"} the limits' speeds, "antennas" [right, left] neutral rad, "max_s" the longest ease;
    None: no ease, motors off at once)."""

    kind: str
    ids: tuple[int, ...]
    port: str | None = None
    baud: int | None = None
    interface: str | None = None
    channel: str | None = None
    bitrate: int | None = None
    series: str | None = None
    url: str | None = None
    ease: dict | None = None


class Guard:
    """The parent's handle on a running guard process."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.proc = proc
        self.released = False

    @classmethod
    def start(cls, targets: list[GuardTarget], *, timeout_s: float = 10.0) -> Guard:
        """Spawn the guard and wait until it has imported the bus libraries and is watching."""
        cmd = [sys.executable, "-c", RUN_FILE, os.path.abspath(__file__)]
        proc = subprocess.Popen(
            cmd,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            close_fds=True,
        )
        assert proc.stdin is not None and proc.stdout is not None
        proc.stdin.write(json.dumps([asdict(t) for t in targets]) + "\n")
        proc.stdin.flush()
        ready, _, _ = select.select([proc.stdout], [], [], timeout_s)
        line = proc.stdout.readline() if ready else ""
        if line.strip() != READY:
            proc.kill()
            proc.wait(timeout=5)
            raise RuntimeError(f"bus guard did not start within {timeout_s:.0f} s (said {line.strip()!r})")
        return cls(proc)

    def release(self, timeout_s: float = 5.0) -> None:
        """The stream shut the robot down itself: tell the guard to exit without touching it."""
        if self.released:
            return
        self.released = True
        try:
            assert self.proc.stdin is not None
            self.proc.stdin.write("done\n")
            self.proc.stdin.close()
        except (BrokenPipeError, OSError, ValueError):
            pass
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=5)
        if self.proc.stdout is not None:
            self.proc.stdout.close()

    def fire(self, timeout_s: float = 15.0) -> int | None:
        """The stream could not turn the robot off itself but lives on: let the guard do it now
        (``fire`` then end of file); waits for it (bounded). Returns its exit status (1 once
        it acted), None if it did not finish in time (it goes on on its own)."""
        if self.released:
            return self.proc.returncode
        self.released = True
        try:
            assert self.proc.stdin is not None
            self.proc.stdin.write(f"{FIRE}\n")
            self.proc.stdin.close()
        except (BrokenPipeError, OSError, ValueError):
            pass
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return None
        finally:
            if self.proc.stdout is not None:
                self.proc.stdout.close()


# ------------------------------------------------------------------ the guard process
def _dynamixel_torque_off(t: dict) -> tuple[int, list[int]]:
    """Broadcast + per-id Torque Enable = 0; returns (rounds sent, ids that confirmed)."""
    import dynamixel_sdk

    from speechact.protocols.dynamixel import BY_NAME

    return _serial_torque_off(
        t, dynamixel_sdk, 2.0, BY_NAME["torque_enable"].address, lambda error: not error & 0x7F
    )


def _feetech_torque_off(t: dict) -> tuple[int, list[int]]:
    """The same on scservo_sdk (a status packet with error bits still confirms: torque is off)."""
    import scservo_sdk

    from speechact.protocols.feetech import SERIES

    series = SERIES[t.get("series") or "sts"]
    addr = series.by_name["torque_enable"].address
    return _serial_torque_off(t, scservo_sdk, series.protocol_end, addr, lambda error: True)


def _serial_torque_off(t: dict, sdk, protocol, addr: int, accepted) -> tuple[int, list[int]]:
    """Broadcast + per-id write of 0 at ``addr`` with a Dynamixel-style SDK module."""
    port = sdk.PortHandler(t["port"])
    deadline = time.monotonic() + OPEN_RETRY_S
    while True:
        try:
            if port.openPort() and port.setBaudRate(int(t["baud"])):
                break
        except OSError:
            pass
        if time.monotonic() > deadline:
            return 0, []
        time.sleep(0.05)
    ph = sdk.PacketHandler(protocol)
    confirmed: set[int] = set()
    sent = 0
    try:
        for _ in range(ROUNDS):
            ph.write1ByteTxOnly(port, sdk.BROADCAST_ID, addr, 0)
            sent += 1
            for sid in t["ids"]:
                if sid not in confirmed:
                    result, error = ph.write1ByteTxRx(port, sid, addr, 0)
                    if result == sdk.COMM_SUCCESS and accepted(error):
                        confirmed.add(sid)
    except OSError:
        pass
    finally:
        try:
            port.closePort()
        except OSError:
            pass
    return sent, sorted(confirmed)


def _can_torque_off(t: dict) -> tuple[int, list[int]]:
    """The exit-MIT-mode frame to every motor; returns (rounds sent, ids that replied)."""
    import can

    from speechact.protocols.mit import MIT_EXIT

    deadline = time.monotonic() + OPEN_RETRY_S
    while True:
        try:
            kw = {"bitrate": t["bitrate"]} if t.get("bitrate") else {}
            bus = can.Bus(interface=t["interface"], channel=t["channel"], **kw)
            break
        except (can.CanError, OSError, ValueError):
            if time.monotonic() > deadline:
                return 0, []
            time.sleep(0.05)
    sent, replied = 0, set()
    try:
        for _ in range(ROUNDS):
            for mid in t["ids"]:
                bus.send(can.Message(arbitration_id=mid, data=MIT_EXIT, is_extended_id=False), timeout=0.05)
            sent += 1
            end = time.monotonic() + 0.05
            while time.monotonic() < end:
                msg = bus.recv(timeout=max(0.0, end - time.monotonic()))
                if msg is None:
                    break
                replied.add(msg.arbitration_id)  # reply ids are per-model; any reply counts as alive
    except (can.CanError, OSError):
        pass
    finally:
        bus.shutdown()
    return sent, sorted(replied)


# Reachy Mini: its daemon's HTTP API (reachy_mini/daemon/app/routers/{state,move,motors}.py).
def http_json(url: str, method: str = "GET", body: dict | None = None):
    """One JSON request (``HTTP_TIMEOUT_S``); raises ``OSError`` / ``ValueError``."""
    import urllib.request

    data = json.dumps(body).encode() if body is not None else None
    req = urllib.request.Request(url, data=data, method=method, headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=HTTP_TIMEOUT_S) as r:
        return json.loads(r.read() or b"null")


def reachy_ease_s(state: dict, ease: dict) -> float:
    """How long the guard's move from ``state`` (``/api/state/full``, head pose as x y z roll
    pitch yaw) to the init pose lasts: no axis above its ease speed at the minimum-jerk peak,
    at most ``ease["max_s"]`` unless the axes' own speed limits need longer."""
    pose = state.get("head_pose") or {}
    xyz = max(abs(float(pose.get(k, 0.0))) for k in ("x", "y", "z"))
    rpy = max(abs(float(pose.get(k, 0.0))) for k in ("roll", "pitch", "yaw"))
    body = abs(float(state.get("body_yaw") or 0.0))
    right, left = (float(a) for a in (state.get("antennas_position") or ease["antennas"]))
    n_r, n_l = ease["antennas"]
    # the API's docs name the order both ways ([right, left] and (left, right)): the larger
    ant = max(abs(right - n_r), abs(left - n_l), abs(right - n_l), abs(left - n_r))
    dist = {"m_s": xyz, "head_rad_s": rpy, "body_rad_s": body, "antenna_rad_s": ant}
    slow = max(MINJERK_PEAK * d / ease[k] for k, d in dist.items())
    fast = max(MINJERK_PEAK * d / ease[k + "_max"] for k, d in dist.items())
    return float(max(min(slow, ease["max_s"]), fast, 0.2))


def _reachy_torque_off(t: dict) -> tuple[int, list[int], str]:
    """Ease to the init pose if the motors are on (bounded), then motors off until the daemon's
    status confirms; returns (rounds sent, [1] if confirmed else [], what was done)."""
    base = t["url"].rstrip("/")
    state, deadline = None, time.monotonic() + OPEN_RETRY_S
    while state is None:
        try:
            state = http_json(base + "/api/state/full?with_control_mode=true&with_head_pose=true")
        except (OSError, ValueError):
            if time.monotonic() > deadline:
                return 0, [], "the daemon does not answer"
            time.sleep(0.1)
    done = "motors were already off" if state.get("control_mode") == "disabled" else "not eased"
    if t.get("ease") and state.get("control_mode") == "enabled":
        try:
            duration = reachy_ease_s(state, t["ease"])
            if math.isfinite(duration):
                move = {"head_pose": {"x": 0, "y": 0, "z": 0, "roll": 0, "pitch": 0, "yaw": 0},
                        "antennas": list(t["ease"]["antennas"]), "body_yaw": 0.0,
                        "duration": duration, "interpolation": "minjerk"}  # fmt: skip
                uuid = (http_json(base + "/api/move/goto", "POST", move) or {}).get("uuid")
                end = time.monotonic() + duration + 1.0
                while time.monotonic() < end:
                    time.sleep(0.1)
                    running = [m.get("uuid") for m in http_json(base + "/api/move/running") or []]
                    if uuid not in running:
                        break
                done = f"eased to the init pose in {duration:.1f} s"
        except (OSError, ValueError, KeyError, TypeError) as e:
            done = f"not eased ({type(e).__name__})"
    sent = 0
    for _ in range(ROUNDS):
        try:
            http_json(base + "/api/motors/set_mode/disabled", "POST")
            sent += 1
        except (OSError, ValueError):
            time.sleep(0.2)
            continue
        end = time.monotonic() + CONFIRM_S
        while time.monotonic() < end:
            try:
                if (http_json(base + "/api/motors/status") or {}).get("mode") == "disabled":
                    return sent, [1], done
            except (OSError, ValueError):
                pass
            time.sleep(0.1)
    return sent, [], done


def _serve() -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    targets = json.loads(sys.stdin.readline() or "[]")
    # Import everything the emergency path needs now, while nothing is urgent.
    kinds = {t["kind"] for t in targets}
    if "can" in kinds:
        import can  # noqa: F401
    if "dynamixel" in kinds:
        import dynamixel_sdk  # noqa: F401
    if "feetech" in kinds:
        import scservo_sdk  # noqa: F401
    if REACHY in kinds:
        import urllib.request  # noqa: F401

    print(READY, flush=True)
    sys.stdout.close()
    why = "the stream process died"
    for line in sys.stdin:
        if line.strip() == "done":
            return 0
        if line.strip() == FIRE:
            why = "the stream could not turn the robot off itself"
            break
    # End of file without "done" (the streaming process is gone), or "fire".
    for t in targets:
        serial = t["kind"] in SERIAL_KINDS
        if t["kind"] == REACHY:
            where = f"reachy-mini daemon at {t['url']}"
        else:
            where = t["port"] if serial else f"{t['interface']}:{t['channel']}"
        fns = {"dynamixel": _dynamixel_torque_off, "feetech": _feetech_torque_off}
        fn = fns.get(t["kind"], _can_torque_off)
        detail = ""
        try:
            if t["kind"] == REACHY:
                sent, confirmed, detail = _reachy_torque_off(t)
            else:
                sent, confirmed = fn(t)
        except Exception as e:  # one bus failing must not stop the others
            sent, confirmed = 0, []
            print(f"speechact guard: {where}: {type(e).__name__}: {e}", file=sys.stderr, flush=True)
        if t["kind"] == REACHY:
            if not sent:
                what = f"motors off could NOT be sent ({detail or 'no answer'}): the motors may still be ON"
            elif confirmed:
                what = f"{detail}; motors off, confirmed by the daemon"
            else:
                what = f"{detail}; motors off sent {sent} times, NOT confirmed: check the robot"
        elif not sent:
            what = "could not open the port: torque is still ON"
        elif serial:
            what = f"torque off sent to ids {t['ids']} ({len(confirmed)} confirmed)"
        else:
            what = f"exit-MIT-mode sent to ids {t['ids']} ({len(confirmed)} replied)"
        print(f"speechact guard: {why}; {where}: {what}", file=sys.stderr, flush=True)
    return 1


if __name__ == "__main__":  # pragma: no cover - run as a process by Guard.start
    sys.exit(_serve())
