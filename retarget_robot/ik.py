"""Arm inverse kinematics on a URDF chain: damped least squares within joint limits (NumPy).

Objective, per frame and arm, in the robot's torso (base link) frame: the human's upper-arm and
forearm unit directions u*, f* (``retarget.Retargeter.arm_segments``, rest-relative, turned
from the SMPL-X torso frame into the base link's axes) and the hand position they give scaled
to the robot's size, h* = s + l_u u* + l_f f* (s: the robot's shoulder point, l_u, l_f: the
robot's upper-arm and forearm lengths at its neutral pose). With e, w the robot's elbow and
wrist points by FK (``kinematics.Chain``), the residual is

    r = [ w_u ((e - s) / l_u - u*),  w_f ((w - e) / l_f - f*),  w_h (w - h*) / (l_u + l_f) ]

When the robot can take both directions, all three terms vanish together; when it cannot (a
limit, a missing degree of freedom), the weights say what matters more. A solve is
Levenberg-Marquardt: step dq = (J^T J + lambda^2 I)^-1 J^T (-r) over the joints not held at a
limit (a joint pushed past its limit is clamped there and the step is solved again without it),
lambda raised when a step does not lower the cost and lowered when it does; at most
``max_iterations`` steps, stopping when the step falls under ``tolerance_rad``.

Continuity: each solve starts from the previous frame's answer (``ArmIk.__call__``), so the arm
follows the nearest solution and does not flip between frames; the damping holds a joint that
the targets do not determine (shoulder yaw with a straight elbow) where it was. Only when that
answer leaves a large residual (cost above ``RESEED_COST``: more than ~3 deg off) is a second
solve started from the middle of the joint ranges, and its answer taken only if it is much
better (cost below ``RESEED_GAIN`` times; after a try that was not, the next waits
``RESEED_WAIT_FRAMES``, so that an arm held at a limit does not pay two solves a frame): a far
first frame, or an arm caught against a limit
in a basin that no longer holds the human's pose (from a cold start, a fifth of far targets
end in such a basin; the middle seed reaches them all). Deterministic: the same targets from
the same state give the same angles, so offline and streaming agree.

Why our own solver rather than ``ikpy``: measured by ``benchmarks/ik_fidelity.py --ikpy`` on the
same chains and frames, ikpy takes 2-4 ms per arm and frame (scipy's least squares with
numerical derivatives) against ~0.45 ms here, and its objective is one end-effector frame (a
position and one axis), so it cannot share an unreachable pose's error between the upper arm
and the forearm.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from speechact.errors import InputError
from speechact.retarget_robot.kinematics import Chain

# SMPL-X torso axes (x = the body's left, y = up, z = forward) -> a URDF base link's axes
# (REP 103: x = forward, y = left, z = up): robot = SMPL_TO_REP103 @ smplx.
SMPL_TO_REP103 = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])

# Tunables (units in the names): what a frame's solve may spend and when it stops.
MAX_ITERATIONS = 12
TOLERANCE_RAD = 1e-4
DAMPING_START = 0.01  # lambda at the start of each frame's solve (residuals are unitless)
DAMPING_MIN, DAMPING_MAX = 1e-4, 10.0
RESEED_COST = float(np.deg2rad(3.0)) ** 2  # a residual this large tries the middle seed as well
RESEED_GAIN = 0.25  # ... and takes its answer when its cost is below this fraction
RESEED_WAIT_FRAMES = 6  # after a middle seed that did not help, frames before the next try


@dataclass(frozen=True)
class IkWeights:
    """Weights of the three residual terms (upper-arm direction, forearm direction, hand)."""

    upper_arm: float = 1.0
    forearm: float = 1.0
    hand: float = 0.5

    def __post_init__(self) -> None:
        for key in ("upper_arm", "forearm", "hand"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
                raise InputError(f"ik weights: key {key!r} must be a number >= 0, got {v!r}")
        if self.upper_arm + self.forearm + self.hand <= 0:
            raise InputError("ik weights: at least one of upper_arm, forearm, hand must be > 0")


@dataclass
class IkResult:
    """One solve: joint angles (chain order), iterations taken, final cost, joints at a limit."""

    q: np.ndarray
    iterations: int
    cost: float
    at_limit: np.ndarray


class ArmIk:
    """IK of one arm: ``chain`` from the torso link to the wrist link, with ``links`` = (shoulder,
    elbow, wrist) as its points of interest.

    lower, upper: the joint limits used (chain order; default: the URDF's), rad. q_neutral: the
    first frame's start and the pose whose segment lengths scale the human's (default: 0
    clipped into the limits). variable: which chain joints the solve moves (default: all); the
    others keep the values given to ``solve`` / ``__call__`` (``q_other``).
    """

    def __init__(
        self,
        chain: Chain,
        *,
        lower: np.ndarray | None = None,
        upper: np.ndarray | None = None,
        q_neutral: np.ndarray | None = None,
        weights: IkWeights | None = None,
        variable: np.ndarray | None = None,
        max_iterations: int = MAX_ITERATIONS,
        tolerance_rad: float = TOLERANCE_RAD,
    ) -> None:
        if len(chain.links) != 3:
            raise InputError(
                f"IK chain {chain.base!r} -> {chain.tip!r}: needs 3 links (shoulder, elbow, wrist), "
                f"got {list(chain.links)}"
            )
        if chain.n == 0:
            raise InputError(f"IK chain {chain.base!r} -> {chain.tip!r} has no moving joints")
        self.chain = chain
        self.lower = np.array(chain.lower if lower is None else lower, dtype=np.float64)
        self.upper = np.array(chain.upper if upper is None else upper, dtype=np.float64)
        if self.lower.shape != (chain.n,) or self.upper.shape != (chain.n,):
            raise InputError(f"IK chain {chain.base!r} -> {chain.tip!r}: limits need {chain.n} values")
        self.variable = np.ones(chain.n, dtype=bool) if variable is None else np.asarray(variable, dtype=bool)
        if self.variable.shape != (chain.n,) or not self.variable.any():
            raise InputError(f"IK chain {chain.base!r} -> {chain.tip!r}: no joint to solve for")
        empty = self.variable & ~(self.lower < self.upper)  # a joint not solved may be locked
        if empty.any():
            bad = [n for n, e in zip(chain.joint_names, empty) if e]
            raise InputError(f"IK chain: joints {bad} have an empty range of motion")
        q0 = np.zeros(chain.n) if q_neutral is None else np.asarray(q_neutral, dtype=np.float64)
        self.q_neutral = np.clip(q0, self.lower, self.upper)
        self.weights = weights or IkWeights()
        self.max_iterations = int(max_iterations)
        self.tolerance_rad = float(tolerance_rad)
        s, e, w = chain.points(self.q_neutral)
        self.upper_arm_m = float(np.linalg.norm(e - s))
        self.forearm_m = float(np.linalg.norm(w - e))
        if self.upper_arm_m < 1e-4 or self.forearm_m < 1e-4:
            raise InputError(
                f"IK chain {chain.base!r} -> {chain.tip!r}: the shoulder, elbow and wrist links "
                f"{list(chain.links)} must be apart (upper arm {self.upper_arm_m:.4f} m, "
                f"forearm {self.forearm_m:.4f} m)"
            )
        wt = self.weights
        self._w = np.repeat([wt.upper_arm, wt.forearm, wt.hand], 3)
        self._q = self.q_neutral.copy()
        self._reseed_wait = 0
        # the middle of each joint's range (the neutral where a range is unbounded)
        mid = (self.lower + self.upper) / 2
        self.q_seed = np.where(np.isfinite(mid), mid, self.q_neutral)

    def reset(self) -> None:
        """Forget the previous frame: the next solve starts from the neutral pose."""
        self._q = self.q_neutral.copy()
        self._reseed_wait = 0

    @property
    def q(self) -> np.ndarray:
        """The last answer (the next solve's start)."""
        return self._q.copy()

    def _residual(self, q: np.ndarray, u: np.ndarray, f: np.ndarray, jac: bool):
        lu, lf = self.upper_arm_m, self.forearm_m
        if jac:
            x, jx = self.chain.point_jacobians(q)
        else:
            x, jx = self.chain.points(q), None
        s, e, w = x
        h = s + lu * u + lf * f
        r = np.concatenate(((e - s) / lu - u, (w - e) / lf - f, (w - h) / (lu + lf))) * self._w
        if not jac:
            return r, None
        js, je, jw = jx
        j = np.concatenate(((je - js) / lu, (jw - je) / lf, (jw - js) / (lu + lf))) * self._w[:, None]
        return r, j

    def solve(
        self, u: np.ndarray, f: np.ndarray, q_start: np.ndarray, q_other: np.ndarray | None = None
    ) -> IkResult:
        """Angles (chain order) for unit directions u, f (base frame), starting from ``q_start``.

        ``q_other``: the values of the joints that are not ``variable`` (default: from
        ``q_start``). Pure: no state is read or changed. Non-finite targets give NaN angles.
        """
        u = np.asarray(u, dtype=np.float64)
        f = np.asarray(f, dtype=np.float64)
        n = self.chain.n
        if not (np.isfinite(u).all() and np.isfinite(f).all()):
            return IkResult(np.full(n, np.nan), 0, float("nan"), np.zeros(n, dtype=bool))
        q = np.asarray(q_start, dtype=np.float64).copy()
        if q_other is not None:
            q[~self.variable] = np.asarray(q_other, dtype=np.float64)[~self.variable]
        if not np.isfinite(q).all():
            return IkResult(np.full(n, np.nan), 0, float("nan"), np.zeros(n, dtype=bool))
        q = np.clip(q, self.lower, self.upper)
        r, j = self._residual(q, u, f, True)
        cost = float(r @ r)
        lam = DAMPING_START
        iterations = 0
        for _ in range(self.max_iterations):
            iterations += 1
            g = j.T @ r
            # joints at a limit whose gradient pushes outward stay there this step
            free = self.variable & ~(((q <= self.lower) & (g > 0)) | ((q >= self.upper) & (g < 0)))
            held = np.zeros(n)  # the moves of the joints taken out of the step (to their limit)
            while True:
                dq = held.copy()
                if free.any():
                    jf = j[:, free]
                    rhs = r + j[:, ~free] @ held[~free]
                    a = jf.T @ jf + (lam * lam) * np.eye(jf.shape[1])
                    dq[free] = np.linalg.solve(a, -(jf.T @ rhs))
                q_try = q + dq
                over = free & ((q_try < self.lower) | (q_try > self.upper))
                if not over.any():
                    break
                # clamp those at their limit and solve again for the others (at most n rounds)
                held[over] = np.clip(q_try[over], self.lower[over], self.upper[over]) - q[over]
                free &= ~over
            q_new = np.clip(q + dq, self.lower, self.upper)
            r_new, j_new = self._residual(q_new, u, f, True)
            cost_new = float(r_new @ r_new)
            step_size = float(np.abs(q_new - q).max()) if n else 0.0
            if cost_new <= cost:
                q, r, j, cost = q_new, r_new, j_new, cost_new
                lam = max(lam * 0.3, DAMPING_MIN)
                if step_size < self.tolerance_rad:
                    break
            else:
                lam = min(lam * 10.0, DAMPING_MAX)
                if step_size < self.tolerance_rad or lam >= DAMPING_MAX:
                    break
        at_limit = self.variable & ((q <= self.lower + 1e-9) | (q >= self.upper - 1e-9))
        return IkResult(q, iterations, cost, at_limit)

    def __call__(self, u: np.ndarray, f: np.ndarray, q_other: np.ndarray | None = None) -> IkResult:
        """Solve from the previous frame's answer (and from the middle seed if that leaves a large
        residual, see the module docstring); keep the answer (NaN targets keep the old one)."""
        if q_other is None:  # the joints not solved keep their last values, from either start
            q_other = self._q
        res = self.solve(u, f, self._q, q_other)
        if self._reseed_wait > 0:
            self._reseed_wait -= 1
        elif res.cost > RESEED_COST:
            alt = self.solve(u, f, self.q_seed, q_other)
            if alt.cost < RESEED_GAIN * res.cost:
                res = alt
            else:
                self._reseed_wait = RESEED_WAIT_FRAMES
        if np.isfinite(res.q).all():
            self._q = res.q.copy()
        return res

    def segments(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unit upper-arm and forearm directions (base frame) of angles q (..., n) by FK."""
        s, e, w = np.moveaxis(self.chain.points(q), -2, 0)
        u, f = e - s, w - e
        return (
            u / np.linalg.norm(u, axis=-1, keepdims=True),
            f / np.linalg.norm(f, axis=-1, keepdims=True),
        )


IK_ARM_KEYS = ("base", "shoulder", "elbow", "wrist", "weights")


@dataclass(frozen=True)
class IkArmSpec:
    """One arm switched to IK by a description's ``ik:`` section (see ``parse_ik_section``).

    base, shoulder, elbow, wrist: URDF link names. joints: the description's joints the solve
    moves (that arm's direction-source joints), chain order.
    """

    arm: str
    base: str
    shoulder: str
    elbow: str
    wrist: str
    weights: IkWeights = field(default_factory=IkWeights)
    joints: tuple[str, ...] = ()


def parse_ik_section(raw, robot) -> tuple[IkArmSpec, ...]:
    """The ``ik:`` section of a robot description -> one ``IkArmSpec`` per arm listed.

    ``robot``: the ``description.Robot`` built so far, with its URDF (``robot.urdf``)::

        ik:
          left:  {shoulder: l_shoulder_link, elbow: l_forearm_link, wrist: l_hand_link}
          right: {shoulder: r_shoulder_link, elbow: r_forearm_link, wrist: r_hand_link,
                  base: base_link, weights: {upper_arm: 1.0, forearm: 1.0, hand: 0.5}}

    The links are those whose origins sit at the shoulder, elbow and wrist centres; ``base``
    (default: the URDF's root link) is the torso frame, REP 103 axes (x forward, y left, z up).
    An arm listed here has its direction-source joints (``source: {direction: ..., arm: ...}``)
    solved by IK instead of the direction mapping: each must be a URDF joint on the chain from
    base to wrist, with sign 1, scale 1 and offset_rad 0 (the URDF's angle is the servo's).
    Other joints on that chain keep their own sources; URDF joints not in the description stay
    at 0. Any problem is an ``InputError`` naming the arm and the key.
    """
    from speechact.retarget_robot.description import ARMS, DirectionSource

    if not isinstance(raw, dict) or not raw:
        raise InputError(f"ik: expected a mapping of arms ({' / '.join(ARMS)}) to links, got {raw!r}")
    urdf = getattr(robot, "urdf", None)
    if urdf is None:
        raise InputError("ik: needs the robot's kinematics: add a top-level 'urdf: path/to/robot.urdf'")
    specs = []
    for arm, araw in raw.items():
        w = f"ik: arm {arm!r}"
        if arm not in ARMS:
            raise InputError(f"ik: key {arm!r} unknown; allowed: {list(ARMS)}")
        if not isinstance(araw, dict):
            raise InputError(f"{w}: expected a mapping with keys shoulder, elbow, wrist, got {araw!r}")
        bad = sorted(set(araw) - set(IK_ARM_KEYS))
        if bad:
            raise InputError(f"{w}: key {bad[0]!r} unknown; allowed: {list(IK_ARM_KEYS)}")
        links = {}
        for key in ("shoulder", "elbow", "wrist"):
            if key not in araw:
                raise InputError(f"{w}: key {key!r} (a URDF link name) is required")
        for key in ("base", "shoulder", "elbow", "wrist"):
            v = araw.get(key, urdf.root if key == "base" else None)
            if not isinstance(v, str) or not v:
                raise InputError(f"{w}: key {key!r} must be a URDF link name, got {v!r}")
            if v not in urdf.links:
                raise InputError(
                    f"{w}: key {key!r}: URDF link {v!r} does not exist (links: {list(urdf.links)})"
                )
            links[key] = v
        wraw = araw.get("weights") or {}
        if not isinstance(wraw, dict):
            raise InputError(f"{w}: key 'weights' must be a mapping, got {wraw!r}")
        bad = sorted(set(wraw) - {"upper_arm", "forearm", "hand"})
        if bad:
            raise InputError(
                f"{w}: weights key {bad[0]!r} unknown; allowed: ['forearm', 'hand', 'upper_arm']"
            )
        try:
            weights = IkWeights(**wraw)
        except InputError as e:
            raise InputError(f"{w}: {e}") from None
        try:
            chain = Chain(
                urdf, links["base"], links["wrist"], (links["shoulder"], links["elbow"], links["wrist"])
            )
        except InputError as e:
            raise InputError(f"{w}: {e}") from None
        on_chain = set(chain.joint_names)
        solved = []
        for j in robot.joints:
            src = j.source
            if not (isinstance(src, DirectionSource) and src.arm == arm):
                continue
            if j.name not in on_chain:
                raise InputError(
                    f"{w}: joint {j.name!r} ({src.quantity}) is not a URDF joint on the chain "
                    f"{links['base']!r} -> {links['wrist']!r} (its joints: {list(chain.joint_names)})"
                )
            for key, neutral in (("sign", 1.0), ("scale", 1.0), ("offset_rad", 0.0)):
                if getattr(j, key) != neutral:
                    raise InputError(
                        f"{w}: joint {j.name!r}: key {key!r} must be {neutral:g} for an IK joint "
                        f"(the URDF's angle is the servo's), got {getattr(j, key):g}"
                    )
            solved.append(j.name)
        if not solved:
            raise InputError(
                f"{w}: no joint to solve: give that arm's joints direction sources "
                "(source: {direction: shoulder_pitch, arm: ...})"
            )
        order = {n: k for k, n in enumerate(chain.joint_names)}
        specs.append(
            IkArmSpec(
                arm,
                links["base"],
                links["shoulder"],
                links["elbow"],
                links["wrist"],
                weights,
                tuple(sorted(solved, key=order.__getitem__)),
            )
        )
    return tuple(specs)
