"""The bus guard: a small second process that turns the servos' torque off if the streaming
process dies without doing it itself (SIGKILL, the OOM killer, a segfault in a native library).

Every orderly way out of ``speechact stream`` eases the robot to neutral and disables torque in
the process itself. A process that is killed outright cannot; the servos' own protections then
decide what happens: a Dynamixel's Bus Watchdog stops it *at its last goal with torque on*
(stiff), an MIT motor's CAN timeout disables it (limp). The guard closes that gap for torque:

- ``Guard.start(targets)`` spawns ``python -m speechact.driver.bus.guard`` with one line of JSON
  on its stdin (the buses: kind, port/baud or interface/channel, the servo/motor ids) and keeps
  the write end of that pipe. The guard ignores SIGINT and SIGTERM (a Ctrl-C or a service stop
  reaches the whole process group: the stream handles it, and the guard must outlive it).
- ``Guard.release()`` after the stream's own shutdown: writes ``done``; the guard exits quietly.
- If the pipe reaches end-of-file without ``done``, the streaming process is gone: the guard
  opens each port (the dead process's handle is closed by the kernel), sends torque-off --
  Dynamixel, Feetech: a broadcast write of Torque Enable = 0 and one write per id, repeated; MIT CAN: the
  exit-mode frame to every motor, repeated -- prints one line per bus on stderr and exits 1.

It cannot bring the robot to neutral (no trajectory is safe without knowing where the servos
are): with torque off the joints go limp where they are, like a normal shutdown's last step.
"""

from __future__ import annotations

import json
import select
import signal
import subprocess
import sys
import time
from dataclasses import asdict, dataclass

OPEN_RETRY_S = 2.0  # the dead process's port handle may take a moment to be released
ROUNDS = 3
READY = "ready"


@dataclass(frozen=True)
class GuardTarget:
    """One bus for the guard: ``kind`` "dynamixel" / "feetech" (port, baud; Feetech: ``series``)
    or "can" (interface, channel)."""

    kind: str
    ids: tuple[int, ...]
    port: str | None = None
    baud: int | None = None
    interface: str | None = None
    channel: str | None = None
    bitrate: int | None = None
    series: str | None = None


class Guard:
    """The parent's handle on a running guard process."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.proc = proc
        self.released = False

    @classmethod
    def start(cls, targets: list[GuardTarget], *, timeout_s: float = 10.0) -> Guard:
        """Spawn the guard and wait until it has imported the bus libraries and is watching."""
        cmd = [sys.executable, "-m", "speechact.driver.bus.guard"]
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


def _serve() -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    targets = json.loads(sys.stdin.readline() or "[]")
    # Import everything the emergency path needs now, while nothing is urgent.
    import can  # noqa: F401
    import dynamixel_sdk  # noqa: F401
    import scservo_sdk  # noqa: F401

    print(READY, flush=True)
    sys.stdout.close()
    for line in sys.stdin:
        if line.strip() == "done":
            return 0
    # End of file without "done": the streaming process is gone.
    for t in targets:
        serial = t["kind"] in ("dynamixel", "feetech")
        where = t["port"] if serial else f"{t['interface']}:{t['channel']}"
        fns = {"dynamixel": _dynamixel_torque_off, "feetech": _feetech_torque_off}
        fn = fns.get(t["kind"], _can_torque_off)
        try:
            sent, confirmed = fn(t)
        except Exception as e:  # one bus failing must not stop the others
            sent, confirmed = 0, []
            print(f"speechact guard: {where}: {type(e).__name__}: {e}", file=sys.stderr, flush=True)
        if not sent:
            what = "could not open the port: torque is still ON"
        elif serial:
            what = f"torque off sent to ids {t['ids']} ({len(confirmed)} confirmed)"
        else:
            what = f"exit-MIT-mode sent to ids {t['ids']} ({len(confirmed)} replied)"
        print(f"speechact guard: the stream process died; {where}: {what}", file=sys.stderr, flush=True)
    return 1


if __name__ == "__main__":  # pragma: no cover - run as a process by Guard.start
    sys.exit(_serve())
