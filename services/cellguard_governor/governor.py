"""The governor's decision, without the bus: inputs (or their absence) -> speed command.

State machine (published on ``health/governor`` with the reason of each transition)::

    INIT  --first valid separation-->  RUN | SLOW | STOP
    RUN <-> SLOW <-> STOP              by the law (after ramps and the restart hold)
    any   --fault-->                   FAULT (override 0 in the same cycle)
    FAULT --fault gone (not latched)-> STOP, restart hold, then RUN/SLOW
    FAULT (latched) --operator reset, fault gone for reset_quiet_s--> STOP, restart hold

Each decision (one per separation, robot state or human sample that changes the picture, and
one per timer tick while an input is missing) is, in order (``Governor._decide``, one method
per step):

1. fail-safe checks: every input present, fresh (age limit), valid (finite, in range,
   sequence increasing per source, stamp not in the future) and consistent (two sources of the
   same quantity agree within a tolerance). Any failure: override 0, state FAULT, fault class
   named; classes in ``latch_faults`` stay FAULT until ``request_reset``. Each input's own
   checks run as it arrives (``on_<input>``), the stored inputs' at the decision
   (``_checked_inputs``).
2. the separation used (``_separation_used``): the measured one, or with look-ahead the
   minimum of it and the predicted separation over the horizon.
3. the law (``_law``): lasota alpha(d), or the largest override keeping d >= S_p (iso15066).
4. comfort (``_comfort``), each of which can only lower the override, in this order: a margin
   below the law's limit (``command_margin_m``), anticipated deceleration (with the protective
   stop judged by the law as it will be once the commands in flight have acted; with a learned
   ``program_path``, wherever the robot is on it, the separation predicted along the path,
   ``_path_separations``, in place of the separation's rate), the restart
   hold (after a stop, the separation must stay above the stop threshold plus a hysteresis for
   ``restart_hold_s``), and the re-acceleration limit. So no ramp ever makes the override
   higher than the law allows at that instant, and no ramp delays a stop.

Speed supervision (``speed_supervision``, where the governor has the robot model): every robot
state also checks that the robot's fastest point, from the joint displacement over
``speed_window_s``, moved no faster than ``robot_speed_full_mps`` x the largest override in force
over the ``speed_grace`` before that window + ``speed_tolerance_mps``; a violation confirmed over
``speed_confirm_s`` stops at once with the latched fault ``override_not_applied``
(``_speed_window``, ``_judge_speed``).

Gentle stops. A speed command acts on the robot only after the controller's reaction (300-500
ms); a stop command acts at once (StopMove), as hard as the controller brakes. So that the
stop finds the robot near rest, the anticipated deceleration looks ahead by that delay
(``ease_lead_s``, by default controller reaction + transport when look-ahead or iso15066 covers
the reaction time): where the measured separation keeps shrinking at its present rate, the
override comes down along a ramp the robot can follow (100 % in ``stop_time_s``) early enough
to reach 0 when the law will. An override the easing alone brings to 0 goes out as *run at
0 %*, not as a stop; only the law (or the hold after its stop) sends the stop. Where the person
moves too fast or appears too late for that (about speed x 1 s beyond the stop point at a
500 ms reaction), the law's stop comes first, at once, as before: safety before comfort.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from cellguard.core.geometry import InvalidInput, UnknownName
from cellguard.core.iso15066 import ISO13855_K_REACH_MPS, ISO13855_K_WALK_MPS, ISO13855_SWITCH_M, iso_override
from cellguard.core.lookahead import (HumanMotion, RobotMotion, bound_min_separation_m, geometric_min_separation_m,
                                      predicted_segments)
from cellguard.core.speed_law import lasota_override_percent
from cellguard.v1 import messages_pb2 as pb
from cellguard_governor.settings import GovernorSettings

STOP = pb.SpeedCommand.STOP
RUN = pb.SpeedCommand.RUN
STATES = ("INIT", "RUN", "SLOW", "STOP", "FAULT")
EASE_STEPS = (0.0, 0.25, 0.5, 0.75, 1.0)   # fractions of the easing time sampled by the anticipation


class Fault(Exception):
    """An input problem found by a check: its class (one of FAULT_CLASSES) and reason."""

    def __init__(self, fault_class: str, reason: str):
        super().__init__(f"{fault_class}: {reason}")
        self.fault_class = fault_class
        self.reason = reason


@dataclass(frozen=True)
class ResetOutcome:
    accepted: bool
    state: str
    reason: str
    fault: str


@dataclass
class _Latest:
    msg: object
    receive_ns: int


class _RobotNow(NamedTuple):
    """The robot at a decision: joints (rad), joint velocities (rad/s), how fast the point
    closest to the person moves towards them and how fast its fastest surface point moves."""
    q: np.ndarray | None
    qd: np.ndarray | None
    toward_mps: float
    max_mps: float


_NO_ROBOT = _RobotNow(None, None, 0.0, 0.0)   # a configuration without the robot state


class _Law(NamedTuple):
    """The law's verdict: its override at the separation used (%), the law as a function of a
    separation (m -> %) as it is now (``at``) and as it will be once the commands in flight
    have acted (``then``; the same as ``at`` unless the protective stop is what S_p relies
    on), and S_p (iso15066; NaN for lasota)."""
    percent: float
    at: Callable[[float], float]
    then: Callable[[float], float]
    protective_distance_m: float = math.nan


class _WindowMax:
    """Largest value over a sliding time window (monotonic deque, O(1) amortised)."""

    def __init__(self, window_ns: int):
        self.window_ns = window_ns
        self._q: deque = deque()

    def add(self, t_ns: int, value: float) -> None:
        q = self._q
        while q and q[-1][1] <= value:
            q.pop()
        q.append((t_ns, value))

    def max(self, t_ns: int) -> float:
        q = self._q
        while q and q[0][0] < t_ns - self.window_ns:
            q.popleft()
        return q[0][1] if q else 0.0


class _InForceMax:
    """The largest override in force at any time since ``since_ns``: the command in force then
    (the newest one commanded at or before it) and every one commanded after it.

    Each command is kept by the time it stopped being in force (when the next one came), in a
    monotonic deque, so the query is O(1) amortised however many commands the window holds."""

    def __init__(self):
        self._q: deque = deque()      # (end_ns, value): value was in force until end_ns
        self.current: float | None = None
        self.first_ns = 0             # time of the first command (0: none yet)

    def add(self, t_ns: int, value: float) -> None:
        if self.current is None:
            self.first_ns = t_ns
        else:
            q = self._q
            while q and q[-1][1] <= self.current:
                q.pop()
            q.append((t_ns, self.current))
        self.current = value

    def max_since(self, since_ns: int) -> float:
        q = self._q
        while q and q[0][0] <= since_ns:
            q.popleft()
        best = self.current if self.current is not None else 0.0
        return max(best, q[0][1]) if q else best


class Governor:
    """The decision logic. ``model`` (a RobotModel) is needed for iso15066 and look-ahead;
    ``workspace`` (a Workspace on that model) for the geometric look-ahead and the program
    path; ``program_path`` (a ``ProgramPath``, ``cellguard learn-path``) when the settings name one."""

    def __init__(self, settings: GovernorSettings, *, model=None, workspace=None, program_path=None):
        self.settings = s = settings
        self.lasota = s.lasota()
        self.iso = s.iso()
        self.is_iso = s.law == "iso15066"
        self.motion = RobotMotion(model) if model is not None else None
        if s.needs_robot_state and self.motion is None:
            raise ValueError(f"law {s.law} / lookahead needs the robot model (model=...)")
        self.workspace = workspace
        if s.needs_workspace and workspace is None:
            raise ValueError("the geometric look-ahead and the program path need a Workspace (workspace=...)")
        self.n_joints = model.chain.n_joints if model is not None else 0
        if s.program_path and program_path is None:
            raise ValueError("program_path is set: the learned path is needed (program_path=ProgramPath)")
        if program_path is not None and program_path.n_joints != self.n_joints:
            raise ValueError(f"program path {s.program_path!r} has {program_path.n_joints} joints, "
                             f"the robot model {self.n_joints}")
        self.path = program_path if s.program_path else None
        self._path_cache = None              # (when, measured separation then, the predicted separations)
        self._path_period_ns = int(s.program_path_period_s * 1e9)
        self._snapshot = None            # robot link twists at the newest robot state
        if self.motion is not None:
            self._q_lo_list = (self.motion.lower_rad - 0.01).tolist()
            self._q_hi_list = (self.motion.upper_rad + 0.01).tolist()
        else:
            self._q_lo_list = self._q_hi_list = None
        self.state = "INIT"
        self.reason = "no separation yet"
        self.fault = ""
        self.latched = False
        self.latched_reason = ""
        self.transitions: list[tuple[str, str, str]] = []   # (from, to, reason), newest last (bounded)
        # per-stream, per-source newest message and last sequence number
        self._seq: dict[tuple[str, str], int] = {}
        self._seps: dict[str, _Latest] = {}
        self._humans: dict[str, _Latest] = {}
        self._human_motion: dict[str, HumanMotion] = {}
        self.robot: pb.RobotState | None = None
        self._robot_q = None
        self._robot_qd = None
        self.last_sep_ns = 0             # receive time of the newest separation (any outcome)
        self.last_valid_ns = 0           # time of the newest decision without a fault
        self.last_fault_ns = 0           # time of the newest decision with a fault
        self.started = False             # a valid separation has been used once
        # comfort state
        self.out_percent = 0.0
        self.out_ns = 0
        self.holding = False
        self.clear_since_ns = 0
        self._d_hist: deque = deque(maxlen=32)
        self._inflight = _WindowMax(int(s.reaction_time_s * 1e9))
        # the controller's applied override (controller_status)
        self.status: pb.ControllerStatus | None = None
        self._commanded: deque = deque()     # (now_ns, override %) over controller_reaction_s
        self._ease_lead_s = s.ease_lead
        self._ease_rate = s.ease_rate_percent_per_s
        # without a lead, tau = 0 gives the law itself: not worth a law evaluation per decision
        self._ease_steps = EASE_STEPS if self._ease_lead_s > 0 else EASE_STEPS[1:]
        self.counters: dict[str, int] = {}
        # speed supervision from the joints (settings.speed_supervised)
        self._speed_on = s.speed_supervised and self.motion is not None
        self._speed_cmds = _InForceMax()     # every command emitted, INIT stops included
        self._joint_hist: deque = deque()    # (joints_stamp_ns, q) spanning >= speed_window_s
        self._speed_window_ns = int(s.speed_window_s * 1e9)
        self._speed_grace_ns = int(s.speed_grace * 1e9)
        self._speed_confirm_ns = int(s.speed_confirm_s * 1e9)
        self._speed_over_since_ns = 0        # joint stamp of the first of the present run of checks over the limit
        self.speed_mps = math.nan            # newest fastest-point speed judged (NaN: none yet)
        self.speed_allowed_mps = math.nan    # what was allowed then

    @property
    def health_reason(self) -> str:
        """The reason for health/governor: the state's reason, and when the speed supervision
        does not run, why (plainly, so that nobody takes it for on)."""
        off = self.settings.speed_supervision_off_reason
        return f"{self.reason}; {off}" if off else self.reason

    # ------------------------------------------------------------------ inputs
    def on_separation(self, sep: pb.Separation, now_ns: int) -> pb.SpeedCommand:
        """A new separation: the decision for it."""
        self.last_sep_ns = now_ns
        cmd = pb.SpeedCommand(human_stamp_ns=sep.human_stamp_ns, joints_stamp_ns=sep.joints_stamp_ns,
                              trigger=sep.trigger, distance_m=math.nan, measured_distance_m=math.nan,
                              protective_distance_m=math.nan)
        try:
            self._check_header("separation", sep.header, now_ns, self.settings.separation_age_limit_s)
            self._seps[sep.header.source_id] = _Latest(sep, now_ns)
            if not sep.valid:
                raise Fault("invalid", f"no valid separation: {sep.error}")
            d = sep.distance_m
            if not math.isfinite(d) or d < 0:
                raise Fault("invalid", f"separation distance {d} is not a finite non-negative number")
            self._check_separation_sources(sep, now_ns)
            return self._decide(cmd, sep, 0.0 if sep.penetrating else d, now_ns)
        except Fault as f:
            return self._fault(cmd, f, now_ns)
        except Exception as exc:   # a bug must stop the robot, not the governor
            return self._fault(cmd, Fault("internal", f"{type(exc).__name__}: {exc}"), now_ns)

    def on_robot_state(self, rs: pb.RobotState, now_ns: int) -> pb.SpeedCommand | None:
        """Store a robot state; a stop command at once if it is faulty or the robot moves faster
        than the commanded override allows (speed supervision), else None."""
        try:
            self._check_header("robot_state", rs.header, now_ns, self.settings.robot_age_limit_s)
            if rs.stale:
                raise Fault("stale", "robot state is stale (no joint sample within its age limit)")
            q_list, qd_list = list(rs.positions_rad), list(rs.velocities_rad_s)
            n = self.n_joints or len(q_list)
            if len(q_list) != n or len(qd_list) != n:
                raise Fault("invalid", f"robot state has {len(q_list)} positions and {len(qd_list)} velocities, "
                                       f"the model {n} joints")
            lo, hi = self._q_lo_list, self._q_hi_list
            for i in range(n):          # plain floats: cheaper than numpy for six joints
                x, v = q_list[i], qd_list[i]
                if not (v - v == 0.0):                       # NaN or infinite
                    raise Fault("invalid", "robot state holds NaN or infinite joint velocities")
                if not (lo[i] <= x <= hi[i] if lo is not None else x - x == 0.0):   # NaN fails too
                    raise Fault("invalid", f"robot joint {i} = {x} rad is NaN or outside its limits")
            q, qd = np.array(q_list), np.array(qd_list)
            window = self._speed_window(rs.joints_stamp_ns, q) if self._speed_on else None
            if self.motion is not None:
                self._snapshot = self.motion.snapshot(q, qd, other_qdot_rad_s=None if window is None else window[1])
            self.robot, self._robot_q, self._robot_qd = rs, q, qd
        except Fault as f:
            self.robot = None
            self._joint_hist.clear()     # a gap: the next speed starts from fresh samples
            self._speed_over_since_ns = 0
            return self._fault(self._empty_cmd(pb.Separation.ROBOT), f, now_ns)
        if window is not None:
            try:
                self._judge_speed(rs.joints_stamp_ns, window[0], window[2], self._snapshot.other_max_surface_speed_mps)
            except Fault as f:
                return self._fault(self._empty_cmd(pb.Separation.ROBOT), f, now_ns)
        return None

    def _speed_window(self, stamp_ns: int, q: np.ndarray):
        """The speed supervision's window ending at this joint sample, when it is to be judged:
        (its first sample's stamp, the mean joint velocity over it, its length ns), else None.
        ``_judge_speed`` then faults ``override_not_applied`` when the robot's fastest point
        moved faster than the overrides commanded allow (SafeMove's tool-speed supervision,
        from the PC side).

        The speed is the displacement over at least ``speed_window_s`` of joint samples, by
        their stamps, not the robot state's velocities: those are a finite difference of two
        consecutive samples stamped when the gateway received them, and one sample that
        arrived 5 ms late turns 8 ms of motion into 3 ms (x2.7; 8.9 m/s measured from a robot
        moving at 1.3 m/s). Over a window W, a reference sample that arrived D late scales the
        speed by (W + D) / W. Samples arrive in order (TCP), so after a stall the backlog comes
        in one burst and only a reference taken inside that burst is late: that happens for one
        or two checks per burst, and a violation counts only once every check over
        ``speed_confirm_s`` (50 ms, six samples) agrees. Random lateness up to J inflates every
        check by up to J / W (10 % for 10 ms), which the tolerance covers. The speed bound is
        the fastest point of the collision geometry (tool included) at the window's mean joint
        velocity, in the newest pose.

        Allowed: robot_speed_full_mps x (the largest override in force at any time from
        ``speed_grace`` before the window's first sample until now_ns) / 100 + the tolerance.
        The controller may still act on an older command that long after a newer one
        (transport, reaction, braking from it), so a decrease is judged only once that time has
        passed. Before the first command, and until the grace has passed after it, the robot's
        speed is not the governor's to judge (the start-up stop is still on its way)."""
        hist = self._joint_hist
        if hist and stamp_ns <= hist[-1][0]:
            return None                  # not a newer sample (no time passed): nothing to judge
        hist.append((stamp_ns, q))
        w = self._speed_window_ns
        while len(hist) > 2 and stamp_ns - hist[1][0] >= w:
            hist.popleft()
        t0, q0 = hist[0]
        dt_ns = stamp_ns - t0
        if dt_ns < w:
            return None                  # not a whole window yet
        first = self._speed_cmds.first_ns
        if first == 0 or first > t0 - self._speed_grace_ns:
            return None                  # no command, or within the grace after the first
        return t0, (q - q0) * (1e9 / dt_ns), dt_ns

    def _judge_speed(self, stamp_ns: int, t0_ns: int, dt_ns: int, speed: float) -> None:
        s = self.settings
        since = t0_ns - self._speed_grace_ns
        override = self._speed_cmds.max_since(since)
        allowed = s.robot_speed_full_mps * override / 100.0 + s.speed_tolerance_mps
        self.speed_mps, self.speed_allowed_mps = speed, allowed
        c = self.counters
        c["speed_checks"] = c.get("speed_checks", 0) + 1
        peak_mm_s = int(speed * 1000)
        if peak_mm_s > c.get("speed_peak_mm_s", 0):
            c["speed_peak_mm_s"] = peak_mm_s
        permille = int(1000 * speed / allowed) if allowed > 0 else 0
        if permille > c.get("speed_peak_permille_of_allowed", 0):
            c["speed_peak_permille_of_allowed"] = permille
        if speed <= allowed:
            self._speed_over_since_ns = 0
            return
        if self._speed_over_since_ns == 0:
            self._speed_over_since_ns = stamp_ns
        over_ns = stamp_ns - self._speed_over_since_ns
        if over_ns < self._speed_confirm_ns:
            return                       # not confirmed yet (one late sample can do this)
        c["speed_violations"] = c.get("speed_violations", 0) + 1
        raise Fault("override_not_applied",
                    f"the robot's fastest point moves at {speed:.2f} m/s (joint displacement over {dt_ns * 1e-6:.0f} ms, "
                    f"above the limit for {over_ns * 1e-6:.0f} ms), above the {allowed:.2f} m/s the override allows "
                    f"({s.robot_speed_full_mps:.2f} m/s x {override:.1f} %, the largest commanded over the "
                    f"{s.speed_grace * 1000:.0f} ms before the window, + {s.speed_tolerance_mps:.2f} m/s tolerance)")

    def on_human(self, pose: pb.HumanPose, now_ns: int) -> pb.SpeedCommand | None:
        """Store a human pose (per source); a stop command at once if faulty, else None."""
        src = pose.header.source_id
        try:
            self._check_header("human", pose.header, now_ns, self.settings.human_age_limit_s)
            if not pose.segments:
                raise Fault("invalid", f"human pose from {src!r} has no segments")
            names, a, b, r = [], [], [], []
            for sg in pose.segments:
                names.append(sg.name)
                a.append((sg.a.x, sg.a.y, sg.a.z))
                b.append((sg.b.x, sg.b.y, sg.b.z))
                r.append(sg.radius_m)
            a, b, r = np.array(a), np.array(b), np.array(r)
            if not (np.isfinite(a).all() and np.isfinite(b).all() and np.isfinite(r).all()) or (r < 0).any():
                raise Fault("invalid", f"human pose from {src!r} holds NaN or a negative radius")
            motion = self._human_motion.setdefault(src, HumanMotion(self.settings.human_speed_window_s))
            motion.add(pose.header.stamp_ns, names, a, b, r)
            self._humans[src] = _Latest(pose, now_ns)
            self._check_human_sources(pose, now_ns)
        except Fault as f:
            self._humans.pop(src, None)
            return self._fault(self._empty_cmd(pb.Separation.HUMAN), f, now_ns)
        return None

    def on_controller_status(self, st: pb.ControllerStatus, now_ns: int) -> pb.SpeedCommand | None:
        """The override the controller's motion task applied: a stop at once (fault
        ``override_not_applied``) when, while the program runs and StopMove does not hold the
        robot, it matches (within the tolerance) none of the overrides this governor commanded
        over the controller's reaction time: a change not applied after that time."""
        s = self.settings
        try:
            key = ("controller_status", st.header.source_id)
            if self.status is not None and self.status.header.source_id == st.header.source_id and \
                    st.header.seq <= self._seq.get(key, 0) and \
                    now_ns - self.status.header.stamp_ns > s.controller_status_age_limit_s * 1e9:
                # A restarted gateway numbers its status frames from 1 again. After its old stream
                # went stale (which stopped the robot already) a lower sequence is a new
                # incarnation, not a replay: start its sequence afresh, as the gateway's command
                # gate does for a restarted governor. Within the age limit it stays a fault.
                del self._seq[key]
            self._check_header("controller_status", st.header, now_ns, s.controller_status_age_limit_s)
            self.status = st
            problem = self._override_disagreement(st, now_ns)
            if problem is not None:
                raise Fault("override_not_applied", f"{problem} (the controller reacts within "
                                                    f"{s.controller_reaction_s * 1000:.0f} ms)")
        except Fault as f:
            return self._fault(self._empty_cmd(pb.Separation.TIMER), f, now_ns)
        return None

    def _override_disagreement(self, st: pb.ControllerStatus, now_ns: int) -> str | None:
        """Why the applied override disagrees with the commanded one, or None."""
        if st.program_state != pb.ControllerStatus.PROGRAM_RUNNING or st.held == pb.ControllerStatus.TRI_TRUE:
            return None     # the robot cannot move: nothing to disagree about (yet)
        window_ns = int(self.settings.controller_reaction_s * 1e9)
        # keep the command in force at the window's start and every one since
        while len(self._commanded) > 1 and self._commanded[1][0] <= now_ns - window_ns:
            self._commanded.popleft()
        if not self._commanded:
            return None
        values = [v for _, v in self._commanded]
        lo, hi = min(values), max(values)
        if not st.acknowledged:
            return None if hi == 0.0 else "the controller has applied no override"
        tol = self.settings.override_tolerance_percent
        applied = st.applied_override_percent
        if applied > hi + tol or applied < lo - tol:
            return (f"the controller applies {applied:.1f} % while {lo:.1f}..{hi:.1f} % was commanded over "
                    f"the last {self.settings.controller_reaction_s * 1000:.0f} ms (its speed server ordered "
                    f"{st.commanded_override_percent:.1f} %)")
        return None

    def on_malformed(self, stream: str, error: str, now_ns: int) -> pb.SpeedCommand:
        """An undecodable or wrong-type message on an input stream."""
        return self._fault(self._empty_cmd(pb.Separation.TIMER), Fault("malformed", f"malformed {stream}: {error}"), now_ns)

    def on_timer(self, now_ns: int) -> pb.SpeedCommand | None:
        """Called every period: a stop command when an input is missing or stale (or a fault is
        latched), else None (commands go out with each new separation)."""
        s = self.settings
        cmd = self._empty_cmd(pb.Separation.TIMER)
        if self.last_sep_ns == 0:
            if self.state == "INIT":
                return self._init_stop(cmd, "no separation yet", now_ns)
            return self._fault(cmd, Fault("missing", "no separation yet"), now_ns)
        age_s = (now_ns - self.last_sep_ns) * 1e-9
        if age_s > s.separation_age_limit_s:
            return self._fault(cmd, Fault("missing", f"no separation for {age_s * 1000:.0f} ms"), now_ns)
        if s.needs_robot_state and self.robot is not None:
            ra = (now_ns - self.robot.header.stamp_ns) * 1e-9
            if ra > s.robot_age_limit_s:
                return self._fault(cmd, Fault("stale", f"robot state is {ra * 1000:.0f} ms old"), now_ns)
        if s.needs_human and self._humans:
            newest = max(h.msg.header.stamp_ns for h in self._humans.values())
            ha = (now_ns - newest) * 1e-9
            if ha > s.human_age_limit_s:
                return self._fault(cmd, Fault("stale", f"human pose is {ha * 1000:.0f} ms old"), now_ns)
        if self.status is not None:
            sa = (now_ns - self.status.header.stamp_ns) * 1e-9
            if sa > s.controller_status_age_limit_s:
                return self._fault(cmd, Fault("stale", f"controller status is {sa * 1000:.0f} ms old"), now_ns)
        elif s.require_controller_status:
            return self._fault(cmd, Fault("missing", "no controller status yet (require_controller_status)"), now_ns)
        if self.latched:
            return self._fault(cmd, None, now_ns)
        return None

    def next_expiry_ns(self) -> int:
        """When the newest stored input goes over its age limit (what ``on_timer`` checks),
        as a time_ns; 0 when there is nothing to expire. The service wakes then, so a lost
        input stops the robot at its age limit, not up to one period later."""
        s = self.settings
        if self.last_sep_ns == 0:
            return 0
        out = self.last_sep_ns + int(s.separation_age_limit_s * 1e9)
        if s.needs_robot_state and self.robot is not None:
            out = min(out, self.robot.header.stamp_ns + int(s.robot_age_limit_s * 1e9))
        if s.needs_human and self._humans:
            newest = max(h.msg.header.stamp_ns for h in self._humans.values())
            out = min(out, newest + int(s.human_age_limit_s * 1e9))
        if self.status is not None:
            out = min(out, self.status.header.stamp_ns + int(s.controller_status_age_limit_s * 1e9))
        return out

    # ------------------------------------------------------------------ reset
    def request_reset(self, now_ns: int) -> ResetOutcome:
        """Operator reset of a latched fault; refused while the fault is still present."""
        s = self.settings
        if not self.latched:
            return ResetOutcome(False, self.state, "nothing to reset: no fault is latched", self.fault)
        fault = self.fault
        if now_ns - self.last_fault_ns < s.reset_quiet_s * 1e9 or self.last_valid_ns <= self.last_fault_ns:
            return ResetOutcome(False, self.state, f"refused: the fault is still present ({self.reason})", fault)
        if (now_ns - self.last_valid_ns) * 1e-9 > s.separation_age_limit_s:
            return ResetOutcome(False, self.state, "refused: no valid input just now", fault)
        self.latched = False
        self.fault = ""
        self.holding = True
        self.clear_since_ns = 0
        self._set("STOP", f"operator reset of latched fault {fault!r}; restart hold")
        return ResetOutcome(True, self.state, f"reset accepted: latched fault {fault!r} cleared; restart after the hold", fault)

    # ------------------------------------------------------------------ checks
    def _check_header(self, stream: str, h, now_ns: int, age_limit_s: float) -> None:
        src = h.source_id
        age_s = (now_ns - h.stamp_ns) * 1e-9
        # The sequence first: every message seen counts, also one refused below for its clock,
        # so that the same message delivered again later (then inside the clock tolerance) is
        # a repeat, not a first delivery.
        key = (stream, src)
        last = self._seq.get(key, 0)
        self._seq[key] = h.seq      # re-baseline: the fault is reported once per jump, not forever
        if h.seq <= last:
            raise Fault("sequence", f"{stream} sequence from {src!r} went back or repeated ({h.seq} after {last})")
        if age_s < -self.settings.clock_tolerance_s:
            raise Fault("clock", f"{stream} from {src!r} is stamped {-age_s * 1000:.1f} ms in the future "
                                 f"(clocks disagree beyond {self.settings.clock_tolerance_s * 1000:.0f} ms)")
        if age_s > age_limit_s:
            raise Fault("stale", f"{stream} is {age_s * 1000:.1f} ms old (limit {age_limit_s * 1000:.0f} ms)")

    def _motion_bound_mps(self) -> float:
        """How fast two measurements of the same separation may drift apart (m/s)."""
        return ISO13855_K_REACH_MPS + self.settings.robot_speed_full_mps

    def _check_separation_sources(self, sep: pb.Separation, now_ns: int) -> None:
        if len(self._seps) < 2:
            return
        tol = self.settings.consistency_tolerance_m
        for src, other in list(self._seps.items()):
            o = other.msg
            if src == sep.header.source_id:
                continue
            if (now_ns - o.header.stamp_ns) * 1e-9 > self.settings.separation_age_limit_s:
                del self._seps[src]
                continue
            if not o.valid:
                continue
            dt = abs(sep.human_stamp_ns - o.human_stamp_ns) * 1e-9
            d1 = 0.0 if sep.penetrating else sep.distance_m
            d2 = 0.0 if o.penetrating else o.distance_m
            if abs(d1 - d2) > tol + self._motion_bound_mps() * dt:
                raise Fault("inconsistent", f"separation sources {sep.header.source_id!r} and {src!r} disagree: "
                                            f"{d1 * 1000:.0f} mm vs {d2 * 1000:.0f} mm")

    def _check_human_sources(self, pose: pb.HumanPose, now_ns: int) -> None:
        if len(self._humans) < 2:
            return
        tol = self.settings.consistency_tolerance_m
        # Segments are matched by (person, name): one pose may carry several people.
        mine = {(sg.person_id or pose.person_id, sg.name): sg for sg in pose.segments}
        for src, other in list(self._humans.items()):
            o = other.msg
            if src == pose.header.source_id:
                continue
            if (now_ns - o.header.stamp_ns) * 1e-9 > self.settings.human_age_limit_s:
                del self._humans[src]
                continue
            dt = abs(pose.header.stamp_ns - o.header.stamp_ns) * 1e-9
            allow = tol + ISO13855_K_REACH_MPS * dt
            for sg in o.segments:
                person = sg.person_id or o.person_id
                m = mine.get((person, sg.name))
                if m is None:
                    continue
                gap = max(math.dist((m.a.x, m.a.y, m.a.z), (sg.a.x, sg.a.y, sg.a.z)),
                          math.dist((m.b.x, m.b.y, m.b.z), (sg.b.x, sg.b.y, sg.b.z)))
                if gap > allow:
                    raise Fault("inconsistent", f"human sources {pose.header.source_id!r} and {src!r} disagree on "
                                                f"{person or 'the person'}'s {sg.name} by {gap * 1000:.0f} mm")

    def _fresh_human(self, now_ns: int):
        """The newest usable human estimate (HumanEstimate) or a Fault."""
        best = None
        for src, latest in self._humans.items():
            if (now_ns - latest.msg.header.stamp_ns) * 1e-9 <= self.settings.human_age_limit_s:
                if best is None or latest.msg.header.stamp_ns > best[1].msg.header.stamp_ns:
                    best = (src, latest)
        if best is None:
            raise Fault("missing", "no fresh human pose (needed for the look-ahead / measured human speed)")
        est = self._human_motion[best[0]].estimate()
        return est

    def _robot_inputs(self, now_ns: int):
        if self.robot is None:
            raise Fault("missing", "no robot state (needed for the robot speed)")
        age_s = (now_ns - self.robot.header.stamp_ns) * 1e-9
        if age_s > self.settings.robot_age_limit_s:
            raise Fault("stale", f"robot state is {age_s * 1000:.1f} ms old")
        return self._robot_q, self._robot_qd

    # ------------------------------------------------------------------ decision
    def _decide(self, cmd: pb.SpeedCommand, sep: pb.Separation, d_meas_m: float, now_ns: int) -> pb.SpeedCommand:
        """The decision for a separation that passed its own checks, in the steps of the module
        docstring: (1) the fail-safe checks of the stored inputs it needs, (2) the separation
        used, (3) the law, (4) comfort; then the command, a stop while a fault is latched.
        A failed check raises Fault (``on_separation`` stops with it)."""
        est, robot = self._checked_inputs(sep, now_ns)
        d_used_m, v_h_mps = self._separation_used(d_meas_m, est, robot)
        cmd.measured_distance_m = d_meas_m
        cmd.distance_m = d_used_m
        law = self._law(d_used_m, robot.toward_mps, v_h_mps, now_ns)
        if self.is_iso:
            cmd.protective_distance_m = law.protective_distance_m
        cmd.law_override_percent = law.percent
        ahead = self._path_separations(est, robot, d_meas_m, law, now_ns) if self.path is not None else None
        out, reason, eased = self._comfort(law, d_used_m, d_meas_m, now_ns, ahead)
        self.started = True
        self.last_valid_ns = now_ns
        if self.latched:
            return self._fault(cmd, None, now_ns)
        # Only the law (or the hold after its stop) stops the robot at once; an override the
        # easing brought to 0 goes out as run at 0 %, which the robot follows along its ramp.
        stop_now = law.percent <= 0.0 or self.holding or not eased
        return self._emit(cmd, out, d_used_m, d_meas_m, reason, now_ns, stop_now=stop_now)

    # 1. fail-safe checks (of the stored inputs; each input's own are in on_<input>)
    def _checked_inputs(self, sep: pb.Separation, now_ns: int) -> tuple[object, _RobotNow]:
        """Step 1: the stored inputs this configuration needs, each present and fresh: the
        newest human estimate (or None when not needed), then the robot's motion at the
        separation's robot point (``_NO_ROBOT`` when not needed). Raises Fault otherwise."""
        s = self.settings
        est = self._fresh_human(now_ns) if s.needs_human else None
        robot = self._robot_now(sep, now_ns) if s.needs_robot_state else _NO_ROBOT
        return est, robot

    def _robot_now(self, sep: pb.Separation, now_ns: int) -> _RobotNow:
        """The robot's joints and speeds for this separation: how fast its closest point moves
        towards the person (never below 0; the point's full speed when the two touch and there
        is no direction) and how fast its fastest surface point moves. Raises Fault when the
        robot state is missing or stale or the separation names an unknown robot body."""
        q, qd = self._robot_inputs(now_ns)
        snap = self._snapshot
        r, h = sep.robot_point, sep.human_point
        nx, ny, nz = h.x - r.x, h.y - r.y, h.z - r.z
        norm = math.sqrt(nx * nx + ny * ny + nz * nz)
        try:
            link = self.motion.body_link_index(sep.robot_link) if sep.robot_link else 0
        except UnknownName as exc:
            raise Fault("invalid", f"separation names an unknown robot body: {exc}") from None
        if snap is None:
            raise Fault("missing", "no robot state (needed for the robot speed)")
        if norm > 1e-9:
            toward = snap.speed_toward(link, r.x, r.y, r.z, nx / norm, ny / norm, nz / norm)
        else:   # touching: no direction; the point's full speed
            toward = snap.speed(link, r.x, r.y, r.z)
        return _RobotNow(q, qd, max(0.0, toward), snap.max_surface_speed_mps)

    # 2. the separation used
    def _separation_used(self, d_meas_m: float, est, robot: _RobotNow) -> tuple[float, float]:
        """Step 2: (the separation used, m; the human speed v_h, m/s). The separation used is
        the measured one, or with look-ahead the smaller of it and the predicted minimum over
        the horizon (geometric: the robot's joints advanced, the person's segments grown or
        moved; bound: the measured one shrunk by both speeds), never below 0."""
        s = self.settings
        horizon_s = s.horizon_s
        v_h_mps = self._human_speed(d_meas_m, est, horizon_s)
        if not (s.lookahead and horizon_s > 0):
            return d_meas_m, v_h_mps
        if s.lookahead_method == "geometric":
            if est is None or not len(est.names):
                raise Fault("missing", "no human pose for the look-ahead")
            try:
                d_pred_m = geometric_min_separation_m(self.workspace, self.motion, robot.q, robot.qd, est,
                                                      horizon_s=horizon_s, steps=s.lookahead_steps,
                                                      mode=s.human_prediction, human_speed_mps=v_h_mps,
                                                      robot_speed_max_mps=robot.max_mps)
            except InvalidInput as exc:
                raise Fault("invalid", f"look-ahead: {exc}") from None
        else:
            d_pred_m = bound_min_separation_m(d_meas_m, horizon_s=horizon_s, human_speed_mps=v_h_mps,
                                              robot_speed_max_mps=robot.max_mps)
        return max(0.0, min(d_meas_m, d_pred_m)), v_h_mps

    def _human_speed(self, d_m: float, est, horizon_s: float) -> float:
        """v_h for the look-ahead growth: measured (at least the floor), fixed, or ISO 13855
        (2.0 m/s when the person could be within 0.5 m during the horizon, else 1.6 m/s)."""
        s = self.settings
        if s.human_speed == "fixed":
            return s.human_speed_mps
        if s.human_speed == "measured":
            if est is None or not math.isfinite(est.speed_mps):
                return ISO13855_K_REACH_MPS          # not measurable yet: the ISO 13855 worst case
            return max(est.speed_mps, s.human_speed_min_mps)
        return ISO13855_K_REACH_MPS if d_m < ISO13855_SWITCH_M + ISO13855_K_WALK_MPS * horizon_s else ISO13855_K_WALK_MPS

    # 3. the law
    def _law(self, d_used_m: float, robot_toward_mps: float, v_h_mps: float, now_ns: int) -> _Law:
        """Step 3: the law's override at the separation used, and the law as a function of the
        separation for the comfort steps (``_Law``): lasota's alpha(d), or with iso15066 the
        largest override keeping the separation >= S_p."""
        if self.is_iso:
            return self._iso_law(d_used_m, robot_toward_mps, v_h_mps, now_ns)

        def law_at(d, _p=self.lasota):
            return lasota_override_percent(d, _p)
        return _Law(lasota_override_percent(d_used_m, self.lasota), law_at, law_at)

    def _iso_law(self, d_used_m: float, robot_toward_mps: float, v_h_mps: float, now_ns: int) -> _Law:
        """iso15066: S_p with the robot's measured speed towards the person, never below what
        the overrides in flight imply; the human speed measured only when so configured. With
        the protective stop the law then is without the in-flight floor (the robot at the
        speed commanded, once the commands in flight have acted)."""
        s = self.settings
        inflight = self._inflight.max(now_ns)
        measured_vh = v_h_mps if s.human_speed == "measured" else None
        frac, sp = iso_override(d_used_m, self.iso, robot_speed_measured_mps=robot_toward_mps,
                                inflight_fraction=inflight, human_speed_mps=measured_vh,
                                reaction_covered=s.lookahead)

        def law_at(d, _iso=self.iso, _v=robot_toward_mps, _i=inflight, _h=measured_vh, _c=s.lookahead):
            return 100.0 * iso_override(d, _iso, robot_speed_measured_mps=_v, inflight_fraction=_i,
                                        human_speed_mps=_h, reaction_covered=_c)[0]

        if s.stops_protect:
            def law_then(d, _iso=self.iso, _h=measured_vh, _c=s.lookahead):
                # once the commands in flight have acted: the robot at the speed commanded
                return 100.0 * iso_override(d, _iso, human_speed_mps=_h, reaction_covered=_c)[0]
        else:
            law_then = law_at
        return _Law(100.0 * frac, law_at, law_then, sp)

    # 3b. the robot's future along its learned program path (comfort only)
    def _path_separations(self, est, robot: _RobotNow, d_meas_m: float, law: _Law,
                          now_ns: int) -> tuple[float, ...] | None:
        """The separation predicted at each of the easing's instants (lead + tau, EASE_STEPS)
        with the robot following its learned program path and the person moving on at its
        measured velocity; None when the robot is on no learned pass, or when no closing the
        robot and the person could manage would let the easing bind (the easing then runs on
        the separation's rate, as without a path).

        Each value is the least over the path from now to that instant: the robot, at the
        largest override in flight, gets at most that far along; at a lower one it is somewhere
        before. Queries: the robot posed at 1/2 and 1 lead and at lead + 1/2 and 1 of the
        easing time of program time x override, the person at the same instants (now: the
        measured separation); the easing's steps take the least up to the next of them. They
        are made every ``program_path_period_s`` at most; in between the last ones are used,
        less however much the measured separation has shrunk since."""
        s = self.settings
        lead_s = self._ease_lead_s
        t_ease_s = 100.0 / self._ease_rate if math.isfinite(self._ease_rate) else 0.0
        horizon_s = lead_s + t_ease_s
        v_h = self.iso.human_speed_mps if math.isfinite(self.iso.human_speed_mps) else 0.0
        closing_mps = max(v_h, ISO13855_K_REACH_MPS) + s.robot_speed_full_mps
        if law.then(d_meas_m - closing_mps * horizon_s - s.command_margin_m) >= 100.0:
            self._path_cache = None
            return None                     # too far for any easing: nothing to predict
        cache = self._path_cache
        if cache is not None and now_ns - cache[0] < self._path_period_ns:
            shrink = min(0.0, d_meas_m - cache[1])
            return tuple(v + shrink for v in cache[2])
        if est is None or not len(est.names):
            self._tally("program_path_no_person")
            return None
        frac = max(self._inflight.max(now_ns), 0.0)
        instants = (0.5 * lead_s, lead_s, lead_s + 0.5 * t_ease_s, horizon_s)
        matches = self.path.locate(robot.q, robot.qd, tolerance_rad=s.program_path_tolerance_rad,
                                   horizon_tau_s=frac * horizon_s)
        if not matches:
            self._tally("program_path_off")
            self._path_cache = None
            return None
        self._tally("program_path_on")
        least, running = [], d_meas_m
        for tau_s in instants:
            segs = predicted_segments(est, tau_s, mode="extrapolate", human_speed_mps=0.0)
            for m in matches:
                q = self.path.ahead(m, frac * tau_s)
                running = min(running, self.workspace.min_distance(q, segs).distance_m)
            least.append(running)
        # EASE_STEPS (0, 1/4, 1/2, 3/4, 1 of the easing time) -> the least up to the next instant
        by_step = {0.0: least[1], 0.25: least[2], 0.5: least[2], 0.75: least[3], 1.0: least[3]}
        out = tuple(by_step[k] for k in self._ease_steps)
        self._path_cache = (now_ns, d_meas_m, out)
        return out

    def _tally(self, name: str) -> None:
        self.counters[name] = self.counters.get(name, 0) + 1

    # 4. comfort
    def _comfort(self, law: _Law, d_used_m: float, d_meas_m: float, now_ns: int,
                 ahead: tuple[float, ...] | None = None) -> tuple[float, str, bool]:
        """Step 4: comfort, each step of which can only lower the override: the margin below
        the law's limit, the anticipated deceleration, the restart hold, then the
        re-acceleration limit; the result never above the law. Returns (the override %, why
        when a step lowered it, else ""; whether the margin or the easing lowered it)."""
        ddot_mps = max(self._separation_rate(now_ns, d_meas_m), -self._motion_bound_mps())
        out, reason, eased = self._keep_margin(law, d_used_m)
        out, reason, eased = self._ease(out, reason, eased, law, d_used_m, ddot_mps, ahead)
        out, reason = self._restart_hold(out, reason, law, d_used_m, now_ns)
        out, reason = self._limit_reacceleration(out, reason, now_ns)
        return min(max(out, 0.0), law.percent, 100.0), reason, eased

    def _keep_margin(self, law: _Law, d_used_m: float) -> tuple[float, str, bool]:
        """``command_margin_m`` below the law's limit: the law then at the separation used less
        the margin. Returns (the override, why, whether the margin lowered it)."""
        margin = self.settings.command_margin_m
        out = law.percent
        if margin > 0 and out > 0:
            cap = law.then(d_used_m - margin)
            if cap < out:
                return cap, f"keeping {margin * 1000:.0f} mm below the law's limit", True
        return out, "", False

    def _ease(self, out: float, reason: str, eased: bool, law: _Law, d_used_m: float,
              ddot_mps: float, ahead: tuple[float, ...] | None = None) -> tuple[float, str, bool]:
        """Anticipated deceleration: where the measured separation shrinks at rate ddot, the
        override stays below law(d + ddot (lead + tau) - margin) + rate tau, so that it never
        has to fall faster than ``rate``; with a lead (the delay before a command acts) the
        override path brings the robot near rest by the time the law calls for the stop. With
        the protective stop (``protective_action: stop``) the law anticipated is the law once
        the commands in flight have acted (``law.then``: without today's in-flight floor,
        which is 0 below S_p at full speed), over a lead of the whole flight, so that no
        command becomes a floor the separation will then be short of; the law itself, with
        that floor, still bounds the command below. With the override as the protective
        action the anticipation keeps the floor: its early 0 is what brings a 0.6 s-late
        override to rest before the law's stop."""
        lead_s, rate, margin = self._ease_lead_s, self._ease_rate, self.settings.command_margin_m
        if not (math.isfinite(rate) and out > 0):
            return out, reason, eased
        t_ease_s = 100.0 / rate
        taus_s = [t_ease_s * k for k in self._ease_steps]
        if ahead is not None:
            # the separation predicted along the learned program path, in place of its rate:
            # the program's next move towards the person is seen before it starts
            predicted, why = ahead, "easing ahead of the program's path"
        elif ddot_mps < 0:
            predicted = [d_used_m + ddot_mps * (lead_s + tau_s) for tau_s in taus_s]
            why = "easing to rest ahead of the stop" if lead_s > 0 else "easing down"
        else:
            return out, reason, eased
        for tau_s, d_m in zip(taus_s, predicted):
            cap = law.then(d_m - margin) + rate * tau_s
            if cap < out:
                out, eased, reason = cap, True, why
        return out, reason, eased

    def _restart_hold(self, out: float, reason: str, law: _Law, d_used_m: float, now_ns: int) -> tuple[float, str]:
        """After a stop of the law or a fault (``_fault`` sets ``holding`` too) the override
        stays 0 until the separation has stayed above the stop threshold plus
        ``restart_hysteresis_m`` for ``restart_hold_s``."""
        s = self.settings
        if law.percent <= 0.0:
            self.holding = True
        if not self.holding:
            return out, reason
        if law.at(d_used_m - s.restart_hysteresis_m) > 0.0:
            if self.clear_since_ns == 0:
                self.clear_since_ns = now_ns
            held_s = (now_ns - self.clear_since_ns) * 1e-9
            if held_s >= s.restart_hold_s:
                self.holding = False
                return out, reason
            return 0.0, f"restart hold {held_s:.2f} of {s.restart_hold_s:.2f} s"
        self.clear_since_ns = 0
        return 0.0, reason

    def _limit_reacceleration(self, out: float, reason: str, now_ns: int) -> tuple[float, str]:
        """The override rises no faster than ``accel_percent_per_s`` from the last one sent."""
        s = self.settings
        if math.isfinite(s.accel_percent_per_s) and out > self.out_percent:
            dt_s = max(0.0, (now_ns - self.out_ns) * 1e-9) if self.out_ns else 0.0
            cap = self.out_percent + s.accel_percent_per_s * dt_s
            if cap < out:
                return cap, reason or "ramping up"
        return out, reason

    def _separation_rate(self, now_ns: int, d_m: float) -> float:
        """Rate of change of the measured separation (m/s) over >= 20 ms, 0 if unknown."""
        h = self._d_hist
        h.append((now_ns, d_m))
        while len(h) > 2 and now_ns - h[1][0] >= 20_000_000:
            h.popleft()
        t0_ns, d0_m = h[0]
        if now_ns - t0_ns < 20_000_000:
            return 0.0
        return (d_m - d0_m) / ((now_ns - t0_ns) * 1e-9)

    # ------------------------------------------------------------------ outputs
    def _empty_cmd(self, trigger) -> pb.SpeedCommand:
        return pb.SpeedCommand(distance_m=math.nan, measured_distance_m=math.nan, protective_distance_m=math.nan,
                               law_override_percent=0.0, trigger=trigger)

    def _emit(self, cmd, out: float, d_used: float, d_meas: float, why: str, now_ns: int, *,
              stop_now: bool = True) -> pb.SpeedCommand:
        cmd.override_percent = out
        pred = f" (predicted {d_used * 1000:.0f} mm)" if d_used != d_meas else ""
        sep_txt = f"separation {d_meas * 1000:.0f} mm{pred}"
        if out <= 0.0 and not stop_now:
            cmd.override_percent = 0.0
            cmd.mode = RUN
            self._set("SLOW", f"{sep_txt}: {why} (override 0 %, law allows {cmd.law_override_percent:.0f} %)")
        elif out <= 0.0:
            cmd.override_percent = 0.0
            cmd.mode = STOP
            if why:
                self._set("STOP", f"{sep_txt}: {why}")
            elif self.is_iso:
                self._set("STOP", f"{sep_txt} below S_p {cmd.protective_distance_m * 1000:.0f} mm")
            else:
                self._set("STOP", f"{sep_txt} below d_stop {self.lasota.d_stop_m * 1000:.0f} mm")
        elif out < 100.0:
            cmd.mode = RUN
            self._set("SLOW", f"{sep_txt}: {why}" if why else f"{sep_txt}: law allows {out:.0f} %")
        else:
            cmd.mode = RUN
            self._set("RUN", f"{sep_txt}: full speed")
        self.fault = ""
        self._record(cmd.override_percent, now_ns)
        cmd.state, cmd.reason = self.state, self.reason
        return cmd

    def _init_stop(self, cmd, reason: str, now_ns: int = 0) -> pb.SpeedCommand:
        cmd.override_percent = 0.0
        if now_ns:
            self._speed_cmds.add(now_ns, 0.0)    # a stop is a command too: the speed is judged from it
        cmd.mode = STOP
        self._set("INIT", reason)
        cmd.state, cmd.reason = self.state, reason
        return cmd

    def _fault(self, cmd: pb.SpeedCommand, fault: Fault | None, now_ns: int) -> pb.SpeedCommand:
        """Stop with state FAULT. ``fault`` None: only the latched fault (inputs are fine)."""
        if fault is not None:
            self.last_fault_ns = now_ns
            self.counters[f"fault_{fault.fault_class}"] = self.counters.get(f"fault_{fault.fault_class}", 0) + 1
            if not self.latched:
                self.fault = fault.fault_class
                if fault.fault_class in self.settings.latch_faults:
                    self.latched = True
                    self.latched_reason = fault.reason
            reason = fault.reason
        else:
            reason = self.latched_reason
        if self.latched:
            reason = f"{reason} [latched {self.fault!r}: operator reset needed]"
        cmd.override_percent = 0.0
        cmd.mode = STOP
        cmd.fault = self.fault
        cmd.latched = self.latched
        self.holding = True
        self.clear_since_ns = 0
        self._set("FAULT", reason)
        self._record(0.0, now_ns)
        cmd.state, cmd.reason = self.state, reason
        return cmd

    def _record(self, override: float, now_ns: int) -> None:
        self.out_percent = override
        self.out_ns = now_ns
        self._inflight.add(now_ns, override / 100.0)
        self._commanded.append((now_ns, override))
        self._speed_cmds.add(now_ns, override)
        if len(self._commanded) > 4096:
            self._commanded.popleft()

    def _set(self, state: str, reason: str) -> None:
        if state != self.state:
            self.transitions.append((self.state, state, reason))
            del self.transitions[:-64]
        self.state, self.reason = state, reason
