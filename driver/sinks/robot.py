"""The robot sink: MotionFrames -> retarget -> safety filter -> bus, at each bus's control rate.

``speechact stream ... --robot ROBOT.yaml [--bus SPEC]``, SPEC = ``mock``,
``dynamixel:PORT[@BAUD]``, ``feetech:PORT[@BAUD]`` or ``can:INTERFACE:CHANNEL`` (``--bus``
overrides the port or channel in the YAML; ``--bus mock`` serves the robot's buses from the
protocol-level mocks in ``speechact.sim`` in-process: a Protocol 2.0 chain on a pseudo-terminal
for Dynamixel buses, an SCS/STS chain on one for Feetech buses, MIT motors on python-can's
virtual interface for CAN buses; ``--bus-faults SPEC`` injects faults into them, see
``speechact.sim.faults``).

Threads: ``write(frame)`` only queues the frame (a full queue drops the oldest). A retarget
thread turns frames into joint targets (``retarget_robot.retarget``; arm directions from the
pose's rotations and the body model's rest skeleton, ``speechact.model.body.skeleton``) and hands
each bus's share to its ``BusController`` (``driver.bus.control``), whose thread runs the safety
supervisor and writes the bus at ``control_hz``. Frames with ``MotionFrame.due_s`` (a
constant-latency stream) are played out at exactly their due times: the command at wall time t
is the pose of audio time t - L (see ``retarget_robot.safety.Timeline``). ``close()`` eases every
bus to neutral, disables torque, and joins all threads with timeouts.

Without argparse (tests, the demo)::

    from speechact.driver.sinks.robot import make_robot_sink
    sink, cleanup = make_robot_sink("config/robots/dxl_upper_body.yaml", bus_spec="mock")
    sink.open()
    for frame in frames:
        sink.write(frame)
    cleanup()               # = sink.close(): neutral, torque off, threads joined, mocks closed
    sink.stats()            # bus_writes, bus_hz, clamped, limit_violations, faults, latency_ms, status
    sink.last_command_rad() # {joint: rad} last command sent (after safety), or None
    sink.mocks              # {bus name: DxlChain | MitMotorBank} when bus_spec == "mock"

``stats()["top_level"]`` holds the keys that ``run_stream`` copies to the top of the stats JSON:
``bus_writes``, ``bus_hz`` (the slowest bus), ``clamped`` (joint-commands changed by the safety
filter while tracking), ``clamps`` ({by_cause: position/velocity/acceleration, by_phase:
ramp/tracking/ease}, all buses; see ``retarget_robot.safety.Supervisor``), ``limit_violations``
(commands outside the limits that reached a bus: always 0), ``faults`` (by kind, all buses;
``not_following``: a servo that stayed far from its goals without closing in, see
``driver.bus.control``; ``bus_watchdog``: a tripped Dynamixel Bus Watchdog, cleared),
``latency_ms`` {p50, p99} from ``MotionFrame.origin_s`` (or the frame's arrival at the sink when
None) to the first bus write that plays that frame. Per bus, ``late_frames`` / ``starved_ticks``
(frames after their due time, ticks that held for a late frame) and ``due_error_ms``.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from pathlib import Path

import numpy as np

from speechact.driver.bus.base import Bus, BusError
from speechact.driver.bus.control import BusController
from speechact.driver.bus.registry import (  # noqa: F401 - the MOCK_* constants: their old import path
    MOCK_LATE_MS,
    MOCK_LATENCY_TIMER_MS,
    MOCK_REPLY_TIMEOUT_MS,
    MOCK_RETRIES,
    MOCK_SETUP_LATENCY_TIMER_MS,
    bus_kind,
)
from speechact.driver.bus.spec import SPEC_HELP, BusSpec, parse_bus_spec
from speechact.driver.stream import SinkFailed
from speechact.errors import InputError
from speechact.frame import MotionFrame
from speechact.model.body.skeleton import Skeleton, skeleton_from_body
from speechact.retarget_robot.description import Robot, load_robot
from speechact.retarget_robot.retarget import Retargeter


def add_arguments(p) -> None:
    """Add the ``robot`` argument group (``--robot``, the Reachy Mini options, ``--bus`` and the other
    robot-sink flags) to parser ``p``."""
    g = p.add_argument_group(
        "robot",
        "Drive a robot described by a YAML file (config/robots/*.yaml): every command passes the "
        "safety filter (limits, velocity, acceleration, start-up ramp, watchdog, shutdown to neutral).",
    )
    g.add_argument(
        "--robot",
        metavar="ROBOT.yaml",
        help="robot description (config/robots/*.yaml), or 'reachy-mini' for a Reachy Mini through its SDK "
        "and daemon (pip install 'speechact[reachy]')",
    )
    g.add_argument(
        "--reachy-host",
        metavar="HOST[:PORT]",
        help="with --robot reachy-mini: where its daemon listens (default localhost:8000)",
    )
    g.add_argument(
        "--reachy-reconnect-s",
        type=float,
        metavar="S",
        help="with --robot reachy-mini: retry a lost daemon link for S seconds (a daemon restart) "
        "before the stream stops (default 15; 0 = stop at once)",
    )
    g.add_argument(
        "--bus",
        metavar="SPEC",
        help=f"{SPEC_HELP}: overrides the port in the YAML; 'mock' simulates the servos in-process",
    )
    g.add_argument(
        "--calibration",
        metavar="FILE.json",
        help="a LeRobot calibration JSON for the robot's Feetech joints (homing offsets, ranges); "
        "same as 'calibration:' in the YAML",
    )
    g.add_argument(
        "--bus-faults",
        metavar="SPEC",
        help="with --bus mock: inject faults, e.g. 'silent:3@2-4,overload:12@5-6,vanish@8-9' "
        "(see `speechact mock-bus --help`)",
    )
    g.add_argument(
        "--no-guard",
        action="store_true",
        help="real buses and Reachy Mini: do not start the bus guard, the second process that turns "
        "torque off if this one is killed (SIGKILL, out of memory); without it a killed stream leaves "
        "Dynamixels stiff at their last goal and Reachy Mini's motors on",
    )


def from_args(args) -> list:
    """The robot sink for ``--robot`` (none without it)."""
    robot_path = getattr(args, "robot", None)
    bus = getattr(args, "bus", None)
    faults = getattr(args, "bus_faults", None)
    calibration = getattr(args, "calibration", None)
    reachy_host = getattr(args, "reachy_host", None)
    if robot_path == "reachy-mini":
        if bus or faults or calibration:
            raise InputError("--bus/--bus-faults/--calibration do not apply to --robot reachy-mini")
        from speechact.driver.sinks.reachy_mini import ReachyMiniSink, parse_host

        reconnect_s = getattr(args, "reachy_reconnect_s", None)
        extra = {} if reconnect_s is None else {"reconnect_timeout_s": reconnect_s}
        return [ReachyMiniSink(*parse_host(reachy_host), guard=not getattr(args, "no_guard", False), **extra)]
    if reachy_host or getattr(args, "reachy_reconnect_s", None) is not None:
        raise InputError("--reachy-host/--reachy-reconnect-s need --robot reachy-mini")
    if not robot_path:
        if bus or faults or calibration:
            raise InputError("--bus/--bus-faults/--calibration need --robot ROBOT.yaml")
        return []
    sink, _cleanup = make_robot_sink(
        robot_path,
        bus_spec=bus,
        faults=faults,
        guard=not getattr(args, "no_guard", False),
        calibration=calibration,
    )
    return [sink]


def make_robot_sink(
    robot_yaml_path: str | Path,
    bus_spec: str | None = "mock",
    *,
    faults: str | None = None,
    name: str = "robot",
    initial_rad: dict[str, float] | None = None,
    body_model=None,
    betas: np.ndarray | None = None,
    bus_options: dict | None = None,
    guard: bool = True,
    calibration: str | Path | None = None,
):
    """A ``RobotSink`` for a description file and a ``--bus`` value; returns ``(sink, cleanup)``.

    Nothing is started until ``sink.open()``. ``bus_spec`` None uses the YAML's ports.
    ``faults`` (mock only) and ``initial_rad`` ({joint: rad}, mock only: where the simulated
    servos start) configure the mocks. ``bus_options`` go to every bus constructor (e.g.
    ``reconnect_timeout_s``). ``calibration``: a LeRobot calibration JSON for the Feetech joints
    (``retarget_robot.calibration``). ``cleanup()`` closes the sink (idempotent).
    """
    robot = load_robot(robot_yaml_path)
    if calibration:
        from speechact.retarget_robot.calibration import apply_lerobot_calibration

        robot = apply_lerobot_calibration(robot, calibration)
    spec = parse_bus_spec(bus_spec) if bus_spec else None
    if faults and (spec is None or spec.kind != "mock"):
        raise InputError("--bus-faults only applies to --bus mock")
    if faults:
        from speechact.sim.faults import FaultSchedule

        FaultSchedule.parse(faults)  # bad specs fail now, with their message
    sink = RobotSink(
        robot,
        bus_spec=spec,
        faults=faults,
        name=name,
        initial_rad=initial_rad,
        body_model=body_model,
        betas=betas,
        bus_options=bus_options,
        guard=guard,
    )
    return sink, sink.close


def build_buses(
    robot: Robot,
    spec: BusSpec | None,
    *,
    faults: str | None = None,
    initial_rad: dict[str, float] | None = None,
    bus_options: dict | None = None,
) -> tuple[dict[str, Bus], dict[str, object]]:
    """Bus objects for a robot and a ``--bus`` spec: ({bus name: Bus}, {bus name: started mock}).

    Each bus's kind is looked up in the bus-kind registry (``driver.bus.registry``): its driver
    class, how ``--bus`` overrides the description, and its protocol-level mock."""
    buses: dict[str, Bus] = {}
    mocks: dict[str, object] = {}
    opts = dict(bus_options or {})
    kinds = {b.name: bus_kind(b.kind) for b in robot.buses}
    if spec is not None and spec.kind != "mock":
        if len(robot.buses) != 1:
            raise InputError(
                f"--bus {spec.kind}: robot {robot.name!r} has {len(robot.buses)} buses; --bus can only "
                "override a single-bus robot (set each port in the YAML instead)"
            )
        b = robot.buses[0]
        if b.kind != spec.kind:
            raise InputError(f"--bus {spec.kind}:...: robot {robot.name!r}'s bus {b.name!r} is {b.kind}")
        robot = kinds[b.name].override(robot, b, spec)
    try:
        for b in robot.buses:
            kind = kinds[b.name]
            joints = robot.joints_on(b.name)
            options = dict(opts)
            if spec is not None and spec.kind == "mock":
                from speechact.sim.faults import FaultSchedule

                init = {j.id: initial_rad[j.name] for j in joints if initial_rad and j.name in initial_rad}
                mock, mock_options = kind.mock(
                    robot, b.name, initial_rad=init, schedule=FaultSchedule.parse(faults)
                )
                mocks[b.name] = mock
                options = {**mock_options, **opts}
            buses[b.name] = kind.driver_cls()(b, joints, **options)
    except BaseException:
        for m in mocks.values():
            m.close()
        raise
    return buses, mocks


def guard_target(bus: Bus):
    """What the bus guard needs to reach a bus's servos after this process is gone."""
    return bus_kind(bus.kind).guard(bus)


def frame_targets(retargeter: Retargeter, frame: MotionFrame, skeleton: Skeleton | None = None) -> np.ndarray:
    """One frame's joint targets (YAML order, before safety). Any failure gives NaN (= hold).

    Arm directions come from the frame's rotations and the retargeter's rest skeleton; joint
    positions are only computed (``skeleton.forward``) for a retargeter that asks for them.
    """
    try:
        joints = frame.joints
        if retargeter.needs_joint_positions and joints is None:
            with np.errstate(all="ignore"):
                joints = skeleton.forward(frame.poses, frame.trans)[0]
        with np.errstate(all="ignore"):
            return retargeter(frame.poses, joints, mouth_open=frame.mouth_open)
    except Exception:
        return np.full(len(retargeter.joint_names), np.nan)


def _pct_ms(values: list[float]) -> dict:
    if not values:
        return {"p50": None, "p99": None}
    a = np.asarray(values) * 1e3
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99))}


class RobotSink:
    """A robot as a stream sink (see the module docstring). Pass ``buses`` to inject bus objects."""

    def __init__(
        self,
        robot: Robot,
        *,
        buses: dict[str, Bus] | None = None,
        bus_spec: BusSpec | None = None,
        faults: str | None = None,
        name: str = "robot",
        initial_rad: dict[str, float] | None = None,
        body_model=None,
        betas: np.ndarray | None = None,
        bus_options: dict | None = None,
        frame_queue: int = 16,
        clock=time.monotonic,
        guard: bool = True,
    ) -> None:
        self.name = name
        self.robot = robot
        self._given_buses = buses
        self._spec = bus_spec
        self._faults = faults
        self._initial_rad = initial_rad
        self._bus_options = bus_options
        self._body_model = body_model
        self._betas = np.zeros(10) if betas is None else np.asarray(betas, dtype=np.float64)
        self._skeleton: Skeleton | None = None
        self._clock = clock
        self.retargeter: Retargeter | None = None  # built in open(), with the body's rest skeleton
        self.controllers: dict[str, BusController] = {}
        self._index: dict[str, np.ndarray] = {}
        self.mocks: dict[str, object] = {}
        self._inbox: deque = deque(maxlen=frame_queue)
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        self._opened = False
        self._closed = False
        self.frames_in = 0
        self.frames_dropped = 0
        self.nonfinite_targets = 0
        self._retarget_s: deque = deque(maxlen=5000)
        self.close_error: str | None = None
        # The bus guard (``driver.bus.guard``) only makes sense for servos outside this process.
        self._want_guard = guard and buses is None and (bus_spec is None or bus_spec.kind != "mock")
        self.guard = None

    # ----------------------------------------------------------------- lifecycle
    def open(self) -> None:
        """Start the mocks (``--bus mock``), open every bus, enable torque, start the threads."""
        if self._opened:
            return
        if self.robot.needs_joint_positions and self._skeleton is None:
            from speechact.model.body.models import load_body_model

            body = self._body_model = self._body_model or load_body_model()
            self._skeleton = skeleton_from_body(body, self._betas)
        if self.retargeter is None:
            self.retargeter = Retargeter(self.robot, rest=self._skeleton)
        if self._given_buses is not None:
            buses, self.mocks = dict(self._given_buses), {}
        else:
            buses, self.mocks = build_buses(
                self.robot,
                self._spec,
                faults=self._faults,
                initial_rad=self._initial_rad,
                bus_options=self._bus_options,
            )
        names = list(self.robot.joint_names)
        started: list[BusController] = []
        if self._want_guard:
            from speechact.driver.bus.guard import Guard

            self.guard = Guard.start([guard_target(b) for b in buses.values()])
        try:
            for b in self.robot.buses:
                joints = self.robot.joints_on(b.name)
                ctrl = BusController(
                    buses[b.name],
                    joints,
                    self.robot.safety,
                    b.control_hz,
                    read_every=1 if bus_kind(b.kind).answers_every_write else b.read_every,
                    name=b.name,
                    clock=self._clock,
                )
                ctrl.start()
                started.append(ctrl)
                self.controllers[b.name] = ctrl
                self._index[b.name] = np.array([names.index(j.name) for j in joints])
        except BusError as e:
            self._abort(started)
            raise InputError(f"robot {self.robot.name!r}: {e}") from None
        except BaseException:
            self._abort(started)
            raise
        self._worker = threading.Thread(target=self._run, name=f"{self.name}-retarget", daemon=False)
        self._worker.start()
        self._opened = True

    def _abort(self, started: list[BusController]) -> None:
        for c in started:
            c.stop()
        for c in started:
            c.join(self.robot.safety.shutdown_timeout_s + 3.0)
        for m in self.mocks.values():
            m.close()
        self.controllers.clear()
        self._release_guard()

    def _release_guard(self) -> None:
        if self.guard is not None:
            self.guard.release()
            self.guard = None

    def write(self, frame: MotionFrame) -> None:
        """Queue a frame for the retarget thread (never blocks; a full queue drops the oldest).

        Raises ``SinkFailed`` once a bus's control loop has ended on its own (the port gave up,
        the loop failed): streaming on would drive nothing while looking fine.
        """
        for name, c in self.controllers.items():
            if c.started and not c.running and c.error:
                raise SinkFailed(f"bus {name!r}: {c.error}")
        with self._lock:
            if len(self._inbox) == self._inbox.maxlen:
                self.frames_dropped += 1
            self._inbox.append((frame, self._clock()))
            self.frames_in += 1
        self._wake.set()

    def close(self) -> None:
        """Ease to neutral, torque off, join every thread (with timeouts), close the mocks."""
        if self._closed:
            return
        self._closed = True
        if not self._opened:
            return
        self._stop.set()
        self._wake.set()
        if self._worker is not None:
            self._worker.join(timeout=2.0)
        for c in self.controllers.values():
            c.stop()
        problems = []
        for name, c in self.controllers.items():
            if not c.join(self.robot.safety.shutdown_timeout_s + 3.0):
                problems.append(f"bus {name!r}: control thread did not stop")
            elif c.error:
                problems.append(f"bus {name!r}: {c.error}")
        for m in self.mocks.values():
            m.close()
        if all(not c.running for c in self.controllers.values()):
            self._release_guard()  # the loops did their own shutdown (else the guard stays armed)
        if self._worker is not None and self._worker.is_alive():
            problems.append("retarget thread did not stop")
        if problems:
            self.close_error = "; ".join(problems)
            raise BusError(self.close_error)

    # ----------------------------------------------------------------- retarget thread
    def _run(self) -> None:
        skeleton = self._skeleton
        while not self._stop.is_set():
            self._wake.wait(timeout=0.05)
            self._wake.clear()
            with self._lock:
                batch = list(self._inbox)
                self._inbox.clear()
            for frame, arrival in batch:
                t0 = time.perf_counter()
                q = frame_targets(self.retargeter, frame, skeleton)
                if not np.isfinite(q).all():
                    self.nonfinite_targets += 1  # frames with NaN targets: the filter holds those joints
                with self._lock:
                    self._retarget_s.append(time.perf_counter() - t0)
                for bname, ctrl in self.controllers.items():
                    ctrl.push(frame.t_s, q[self._index[bname]], arrival, frame.origin_s, frame.due_s)

    # ----------------------------------------------------------------- state
    def take_messages(self) -> list[str]:
        """Operator messages from every bus since the last call (faults, recoveries, the loss of
        a port, reconnect attempts, the give-up, an unconfirmed torque-off)."""
        return [m for c in self.controllers.values() for m in c.take_messages()]

    def last_command_rad(self) -> dict[str, float] | None:
        """The latest command sent to the buses (after safety), {joint: rad}; None before the first."""
        out: dict[str, float] = {}
        for c in self.controllers.values():
            cmd = c.last_command()
            if cmd:
                out.update(cmd)
        return out or None

    def present_rad(self) -> dict[str, float]:
        """The latest present positions read back from the servos."""
        out: dict[str, float] = {}
        for c in self.controllers.values():
            out.update(c.present())
        return out

    def stats(self) -> dict:
        """The run's robot stats: totals over every bus (writes, the slowest bus's rate, clamps, limit /
        velocity / acceleration violations, faults, recoveries, torque-off, latency ms) at the top
        level, the status line, the run's counters, retarget ms and each bus controller's own stats
        (``buses``). Any thread."""
        per = {name: c.stats() for name, c in self.controllers.items()}
        with self._lock:
            retarget_s = list(self._retarget_s)
        faults: dict[str, int] = {}
        recoveries: dict[str, int] = {}
        for s in per.values():
            for k, v in s["faults"].items():
                faults[k] = faults.get(k, 0) + v
            for k, v in s["recoveries"].items():
                recoveries[k] = recoveries.get(k, 0) + v
        lat = [x for c in self.controllers.values() for x in c.latencies_s()]
        clamps = {"by_cause": {}, "by_phase": {}}
        for st in per.values():
            for group in ("by_cause", "by_phase"):
                for k, v in st["clamps"][group].items():
                    clamps[group][k] = clamps[group].get(k, 0) + v
        top = {
            "bus_writes": sum(s["bus_writes"] for s in per.values()),
            "bus_hz": min((s["bus_hz"] for s in per.values()), default=0.0),
            "clamped": sum(s["clamped"] for s in per.values()),
            "clamps": clamps,
            "limit_violations": sum(s["limit_violations"] for s in per.values()),
            "self_collisions_avoided": sum(s["self_collisions_avoided"] for s in per.values()),
            "faults": faults,
            "recoveries": recoveries,
            "torque_off": all(s["torque_off"] for s in per.values()) if per else None,
            "latency_ms": _pct_ms(lat),
        }
        return {
            **top,
            "robot": self.robot.name,
            "status": self._status_line(per, top),
            "frames_in": self.frames_in,
            "frames_dropped": self.frames_dropped,
            "nonfinite_targets": self.nonfinite_targets,
            "velocity_violations": sum(s["velocity_violations"] for s in per.values()),
            "acceleration_violations": sum(s["acceleration_violations"] for s in per.values()),
            "late_frames": sum(s["late_frames"] for s in per.values()),
            "starved_ticks": sum(s["starved_ticks"] for s in per.values()),
            "not_following": sum(s["not_following"] for s in per.values()),
            "retarget_ms": _pct_ms(retarget_s),
            "buses": per,
            "close_error": self.close_error,
            "top_level": top,
        }

    def _status_line(self, per: dict, top: dict) -> str:
        if not per:
            return f"robot {self.robot.name}: not started"
        phases = "/".join(sorted({s["phase"] for s in per.values()}))
        lat = top["latency_ms"]["p50"]
        lat_s = f"{lat:.0f}ms" if lat is not None else "-"
        hz = min(s["recent_hz"] for s in per.values())
        bad = [
            f"{j}={h}"
            for s in per.values()
            if s["phase"] != "done" and not s["link"]
            for j, h in s["health"].items()
            if h != "ok"
        ]
        bad += [f"{j}=not_following" for s in per.values() for j in s["not_following_now"]]
        nf = sum(top["faults"].values())
        cause, phase = top["clamps"]["by_cause"], top["clamps"]["by_phase"]
        clamp = (
            f"clamp {top['clamped']} (pos {cause.get('position', 0)} vel {cause.get('velocity', 0)} "
            f"acc {cause.get('acceleration', 0)}; start {phase.get('ramp', 0)} ease {phase.get('ease', 0)})"
        )
        line = f"robot {phases} {hz:.0f}Hz lat {lat_s} {clamp} faults {nf}"
        if top.get("self_collisions_avoided"):
            line += f" self-collisions avoided {top['self_collisions_avoided']}"
        for name, s in per.items():  # a lost port or a stopped loop outranks everything else
            if s["link"]:
                line += f" [{name}: {s['link']}]"
            elif not s["running"] and s["error"]:
                line += f" [{name}: STOPPED: {s['error'][:60]}]"
        if bad:
            line += " [" + ", ".join(bad[:3]) + (" ..." if len(bad) > 3 else "") + "]"
        return line
