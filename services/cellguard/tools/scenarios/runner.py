"""Run one scenario under one speed law through the whole loop, as separate processes.

For each run the runner writes, in the run's folder: the motion script(s), a cellguard JSON5
configuration (``governor``: the law's section; ``mocap``: source ``scripted``), and then

1. starts ``cellguard up -c config.json5 --emulator-arg=--reaction-delay-ms=...`` (the
   emulator, recorder, joints, distance, governor, gateway and the scripted mocap, each its
   own process, on a loopback Zenoh router of its own);
2. follows the robot's program phase from ``joints/raw`` (``ProgramClock``) and, once the
   robot has run ``settle_s``, chooses script time 0 so that the hand arrives when the robot
   (at its present speed) is at the planned phase, and writes it to the start file the mocap
   source is waiting for (a second sensor, for a swap, is started here and reads the same
   file);
3. stops the cell (SIGINT) ``tail_s`` after the script ends and records ``run.json``.

Nothing here judges the outcome: ``cellguard.tools.scenarios.truth`` does, from the recording.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cellguard.runtime.bus import open_session
from cellguard.runtime.config import BusSettings, ConfigError, load_settings
from cellguard.runtime.streams import key
from cellguard.telemetry.recording_files import segments
from cellguard.tools.learn_path import learn_from_recording
from cellguard.v1 import messages_pb2 as pb
from cellguard_governor.settings import GovernorSettings
from cellguard_mocap.motion import DEFAULT_ARM, ArmScript
from cellguard_mocap.scripted import write_start_file
from cellguard.tools.scenarios.plan import Program, plan_approach
from cellguard.tools.scenarios.suite import Scenario, Suite, portable_path

STOP_TIMEOUT_S = 90.0
SERVICES_EXIT_S = 20.0     # after cellguard up has gone, its services must be gone too (recording whole)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cellguard_exe() -> list[str]:
    exe = os.path.join(os.path.dirname(sys.executable), "cellguard")
    if os.path.exists(exe):
        return [exe]
    found = shutil.which("cellguard")
    return [found] if found else [sys.executable, "-m", "cellguard.tools.cli"]


def _mocap_exe() -> list[str]:
    exe = os.path.join(os.path.dirname(sys.executable), "cellguard-mocap")
    return [exe] if os.path.exists(exe) else [sys.executable, "-m", "cellguard_mocap.main"]


# ---------------------------------------------------------------------------- availability

def law_available(section: dict) -> tuple[bool, str]:
    """Whether this build's governor accepts a law's settings section (and why not)."""
    try:
        load_settings("governor", GovernorSettings, file_data={"governor": dict(section)}, env={})
    except (ConfigError, TypeError, ValueError) as exc:
        return False, str(exc)
    return True, ""


# ---------------------------------------------------------------------------- the program's path
LEARN_PATH = "learn"
"""A law's ``program_path: learn``: the runner learns the robot program's path first
(``learn_program_path``) and gives the law the file."""
LEARN_CYCLES = 2.0


def learn_program_path(suite: Suite, law: str, out_dir: str | os.PathLike, *, program_speed_fraction: float,
                       reaction_delay_ms: float, log=print) -> Path:
    """The robot program's path as a cell learns it: the whole cell run with the person far
    away for ``LEARN_CYCLES`` cycles of the program and more, under ``law`` without a path,
    then ``cellguard learn-path`` on its recording (``learn_path.learn_from_recording``).
    Returns the file (kept: a second call, or ``--resume``, reuses it). Raises RuntimeError
    when the run fails."""
    out = Path(out_dir)
    path = out / "program_path.npz"
    if path.exists():
        return path
    period_s = Program(program_speed_fraction).trajectory.period_s
    script = {"start_m": [0.0, -4.0, 0.1], "reach_dir": [0.0, 1.0, 0.0],
              "moves": [{"label": "away", "hold_s": LEARN_CYCLES * period_s + 1.0}]}
    scenario = Scenario(name="learn_program_path", kind="script", script=script,
                        program_speed_fraction=program_speed_fraction, reaction_delay_ms=reaction_delay_ms,
                        description="the person away: the robot runs its program for the path to be learned")
    section = {k: v for k, v in suite.laws[law].items() if k != "program_path"}
    learning = dataclasses.replace(suite, laws={**suite.laws, "learn_program_path": section})
    log(f"learning the program's path: {LEARN_CYCLES:g} cycles with the person away, under {law} without a path")
    rec = run_scenario(scenario, learning, "learn_program_path", out / "run", log=log)
    if rec.get("status") != "ran":
        raise RuntimeError(f"the run to learn the program's path failed: {rec.get('reason', rec.get('status'))}")
    learned = learn_from_recording(rec["recording"])
    learned.save(path)
    log(f"  learned {len(learned.q_rad)} samples, {learned.duration_s:.1f} s of program time: {path}")
    return path


def with_learned_paths(suite: Suite, laws, scenarios, out_dir: str | os.PathLike, *, log=print) -> Suite:
    """``suite`` with every law of ``laws`` whose ``program_path`` is ``learn`` given the path
    learned for the scenarios' robot program (one learning run for them all)."""
    learners = [law for law in laws if (suite.laws.get(law) or {}).get("program_path") == LEARN_PATH]
    if not learners:
        return suite
    fractions = {sc.program_speed_fraction for sc in scenarios}
    if len(fractions) != 1:
        raise RuntimeError(f"laws {', '.join(learners)} learn the program's path, but the scenarios run "
                           f"{len(fractions)} programs (program_speed_fraction): run them apart")
    (fraction,) = fractions
    delay = scenarios[0].reaction_delay_ms if scenarios else 400.0
    path = learn_program_path(suite, learners[0], Path(out_dir) / "program_path", program_speed_fraction=fraction,
                              reaction_delay_ms=delay, log=log)
    laws_now = dict(suite.laws)
    for law in learners:
        laws_now[law] = {**suite.laws[law], "program_path": str(path)}
    return dataclasses.replace(suite, laws=laws_now)


# ---------------------------------------------------------------------------- program clock

class ProgramClock:
    """The robot's program phase (trajectory time tau, s) from its joint positions.

    A table of the program at 2 ms of trajectory time; each sample is matched to the nearest
    entry a little ahead of the previous estimate (continuity), falling back to a global search
    when nothing near matches (start, or a wrong guess at an ambiguous pose)."""

    STEP_S = 0.002

    def __init__(self, program: Program):
        tr = program.trajectory
        self.period_s = tr.period_s
        self.taus = np.arange(0.0, tr.period_s, self.STEP_S)
        self.table = np.array([tr.position_rad(t) for t in self.taus])
        self.tau_s: float | None = None
        self.unwrapped_s = 0.0
        self.last_t_s = 0.0
        self._speed_est = 0.0
        self._history: collections.deque = collections.deque(maxlen=200)   # (t_s, unwrapped tau)

    TOLERANCE_RAD = 2e-3

    def update(self, t_s: float, q_rad) -> float:
        q = np.asarray(q_rad, dtype=float)
        n = len(self.taus)
        if self.tau_s is not None:
            # Candidates a little behind to well ahead; among those matching, the one nearest to
            # the prediction (previous phase + speed x elapsed): at rest in a dwell every dwell
            # entry matches, and the mirror-image segments either side of it are told apart.
            offsets = np.arange(-2, 80)
            idx = (int(round(self.tau_s / self.STEP_S)) + offsets) % n
            err = np.max(np.abs(self.table[idx] - q), axis=1)
            ok = err < self.TOLERANCE_RAD
            if ok.any():
                pred = self._speed_est * max(0.0, t_s - self.last_t_s)
                gap = np.abs(offsets * self.STEP_S - pred)
                k = int(np.argmin(np.where(ok, gap, np.inf)))
                step = float(offsets[k] * self.STEP_S)
                dt = t_s - self.last_t_s
                if ok.sum() <= 8 and dt > 0:            # unambiguous: learn the speed
                    self._speed_est = 0.7 * self._speed_est + 0.3 * max(0.0, step / dt)
                self.unwrapped_s += step
                self.tau_s = float(self.taus[idx[k]])
                self.last_t_s = t_s
                self._history.append((t_s, self.unwrapped_s))
                return self.tau_s
        err = np.max(np.abs(self.table - q), axis=1)
        ok = err < self.TOLERANCE_RAD
        if self.tau_s is not None and ok.any():
            ahead = (self.taus - self.tau_s) % self.period_s      # the nearest match ahead
            k = int(np.argmin(np.where(ok, ahead, np.inf)))
        else:
            k = int(np.argmin(err))
        self.tau_s = float(self.taus[k])
        self.last_t_s = t_s
        self._history.clear()
        self._history.append((t_s, self.unwrapped_s))
        return self.tau_s

    def speed(self, window_s: float = 0.3) -> float:
        """Path speed fraction (d tau / dt) over the last ``window_s`` seconds."""
        if len(self._history) < 2:
            return 0.0
        t1, u1 = self._history[-1]
        for t0, u0 in self._history:
            if t1 - t0 <= window_s:
                break
        if t1 - t0 < 0.05:
            return 0.0
        return max(0.0, (u1 - u0) / (t1 - t0))

    def running_since(self, min_speed: float = 0.9) -> float:
        """How long (s) the path speed has been at least ``min_speed`` (0 if not now)."""
        h = list(self._history)
        if len(h) < 2:
            return 0.0
        t_end, u_end = h[-1]
        dur = 0.0
        for (t0, u0), (t1, u1) in zip(reversed(h[:-1]), reversed(h[1:])):
            if t1 - t0 <= 0 or (u1 - u0) / (t1 - t0) < min_speed * 0.5:
                break
            dur = t_end - t0
        # the average over the span must also be near full speed
        if dur > 0:
            t0 = t_end - dur
            u0 = next(u for t, u in h if t >= t0)
            if (u_end - u0) / max(dur, 1e-9) < min_speed:
                return 0.0
        return dur


# ---------------------------------------------------------------------------- preparation

@dataclass(frozen=True)
class Prepared:
    script: dict                 # script of the (first) sensor, with start_file
    truth: dict                  # the person (no dropouts, no sensor windows)
    extra_scripts: tuple         # (source_id, script) of further sensors (swap)
    arrival_script_s: float
    sync_tau_s: float | None
    plan_info: dict


def prepare(scenario: Scenario, suite: Suite, start_file: str) -> Prepared:
    """The scripted person of a scenario (planned on the robot program, or the suite's own)."""
    program = Program(scenario.program_speed_fraction)
    human = dict(suite.human)
    arm = human.pop("arm", None) or {}
    arm = {**DEFAULT_ARM, **arm}
    if scenario.kind == "approach":
        kw = {k: human[k] for k in ("start_distance_m", "accel_mps2", "hold_s", "withdraw_speed_mps", "walk_in_m",
                                    "walk_speed_mps", "away_s", "depth_m", "clearance_m", "lead_m") if k in human}
        kw.update(scenario.plan)
        plan = plan_approach(part=scenario.target, direction=scenario.direction,
                             hand_speed_mps=scenario.hand_speed_mps, program=program, arm=arm,
                             meet_joint1_rad=scenario.meet_joint1_rad, **kw)
        truth, arrival, sync_tau, info = plan.script, plan.arrival_script_s, plan.sync_tau_s, plan.info
    else:
        truth = dict(scenario.script)
        truth.setdefault("arm", arm)
        compiled = ArmScript.from_dict(truth)
        sync = scenario.sync or {}
        arrival = float(sync.get("script_s", compiled.events().get("approach", (0, 0))[1]))
        sync_tau = float(sync["tau_s"]) if "tau_s" in sync else None
        info = {"kind": "script"}
    truth = {k: v for k, v in truth.items() if k not in ("dropouts", "active", "offset_m", "start_file")}
    main = dict(truth, start_file=start_file)
    if scenario.dropouts_s:
        main["dropouts"] = [[arrival + a, arrival + b] for a, b in scenario.dropouts_s]
    extra = ()
    if scenario.swap:
        sw = scenario.swap
        t_swap = arrival + float(sw.get("at_s", -0.3))
        overlap = float(sw.get("overlap_s", 0.2))
        main["active"] = [-1e9, t_swap]
        second = dict(truth, start_file=start_file, active=[t_swap - overlap, 1e9],
                      offset_m=list(sw.get("offset_m", (0.0, 0.0, 0.0))))
        extra = (("mocap/scripted-b", second),)
        info = dict(info, swap_at_script_s=t_swap, swap_overlap_s=overlap)
    ArmScript.from_dict(main)
    return Prepared(main, truth, extra, arrival, sync_tau, info)


def write_config(path: Path, *, governor: dict, script_path: str, rate_hz: float = 500.0) -> None:
    cfg = {"governor": dict(governor), "mocap": {"source": "scripted", "script": script_path, "rate_hz": rate_hz}}
    path.write_text(json.dumps(cfg, indent=2) + "\n", encoding="utf-8")


# ---------------------------------------------------------------------------- the run

class _Joints:
    """joints/raw (and the governor's health) from the runner's own Zenoh session (callbacks
    only store)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.samples: collections.deque = collections.deque(maxlen=4000)
        self.governor_health = None

    def on_health(self, sample):
        msg = pb.Health()
        try:
            msg.ParseFromString(sample.payload.to_bytes())
        except Exception:
            return
        with self.lock:
            self.governor_health = (msg.state, msg.reason)

    def on_sample(self, sample):
        msg = pb.JointSample()
        try:
            msg.ParseFromString(sample.payload.to_bytes())
        except Exception:
            return
        with self.lock:
            self.samples.append((msg.received_ns or msg.header.stamp_ns, tuple(msg.positions_rad)))

    def take(self):
        with self.lock:
            out = list(self.samples)
            self.samples.clear()
        return out


class CellNotReady(RuntimeError):
    """The cell did not come up with the robot running (a start-up problem, not the law's doing)."""


def run_scenario(scenario: Scenario, suite: Suite, law: str, out_dir: str | os.PathLike, *,
                 log=print, attempts: int = 2) -> dict:
    """Run one scenario under one law; returns (and writes) ``run.json`` in ``out_dir``.

    Before the person comes in the robot must run at full speed (every law lets it, the person
    being far away); when it does not, the cell did not start properly and the run is tried
    again, up to ``attempts`` times (``run.json`` records the attempts and why)."""
    failures = []
    for attempt in range(1, attempts + 1):
        rec = _run_once(scenario, suite, law, out_dir, log=log)
        if rec.get("status") != "error" or not rec.get("retry"):
            break
        failures.append(rec.get("reason", ""))
        log(f"  attempt {attempt} failed ({rec.get('reason')}); " + ("retrying" if attempt < attempts else "giving up"))
        # keep the failed attempt's logs for diagnosis; the next attempt starts clean
        failed_dir = Path(out_dir) / f"failed_attempt_{attempt}"
        shutil.rmtree(failed_dir, ignore_errors=True)
        failed_dir.mkdir()
        for name in ("cell", "up.log"):
            if (Path(out_dir) / name).exists():
                shutil.move(str(Path(out_dir) / name), str(failed_dir / name))
        for seg in segments(str(failed_dir / "cell")):
            os.unlink(seg.path)         # large, and the logs say what went wrong
    rec["attempts"] = attempt
    rec["failed_attempts"] = failures
    (Path(out_dir) / "run.json").write_text(json.dumps(rec, indent=2, default=str))
    return rec


def _run_once(scenario: Scenario, suite: Suite, law: str, out_dir: str | os.PathLike, *, log=print) -> dict:
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    section = suite.laws[law]
    record = {"scenario": scenario.as_dict(), "law": law, "governor": section, "suite": portable_path(suite.path),
              "out": str(out), "status": "started"}
    ok, why = law_available(section or {})
    if not ok or section is None:
        record.update(status="not available", reason=why or "law not defined")
        (out / "run.json").write_text(json.dumps(record, indent=2, default=str))
        return record
    start_file = str(out / "script_start_ns")
    if os.path.exists(start_file):
        os.unlink(start_file)
    prep = prepare(scenario, suite, start_file)
    (out / "script.json").write_text(json.dumps(prep.script, indent=1))
    (out / "truth_script.json").write_text(json.dumps(prep.truth, indent=1))
    extra_paths = []
    for i, (sid, scr) in enumerate(prep.extra_scripts):
        p = out / f"script_{i + 2}.json"
        p.write_text(json.dumps(scr, indent=1))
        extra_paths.append((sid, str(p)))
    write_config(out / "config.json5", governor=section, script_path=str(out / "script.json"))
    record.update(plan=prep.plan_info, arrival_script_s=prep.arrival_script_s, sync_tau_s=prep.sync_tau_s,
                  script_duration_s=ArmScript.from_dict(prep.truth).duration_s)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cell_dir = out / "cell"
    cmd = _cellguard_exe() + ["up", "-c", str(out / "config.json5"), "--out", str(cell_dir), "-l", endpoint,
                              "--no-rerun", f"--startup-timeout-s={float(suite.run['startup_timeout_s']):g}",
                              f"--emulator-arg=--reaction-delay-ms={scenario.reaction_delay_ms:g}",
                              "--emulator-arg=--reaction-jitter-ms=0",  # the scenario's delay, exactly
                              f"--emulator-arg=--program-speed-fraction={scenario.program_speed_fraction:g}"]
    record["command"] = cmd
    stdout = open(out / "up.log", "wb")
    t_launch = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=stdout, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            start_new_session=True)
    extra_procs: list[subprocess.Popen] = []
    session = None
    try:
        session, joints = _connect(endpoint, proc, timeout_s=float(suite.run["startup_timeout_s"]))
        # Further sensors start now (they announce themselves but publish nothing before their
        # window), so a slow start-up cannot delay a swap.
        for sid, path in extra_paths:
            extra_procs.append(subprocess.Popen(
                _mocap_exe() + ["-m", "client", "-e", endpoint, "--source", "scripted", "--script", path,
                                "--source-id", sid],
                stdout=open(out / f"mocap_{sid.replace('/', '_')}.log", "wb"), stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL, start_new_session=True))
        clock = ProgramClock(Program(scenario.program_speed_fraction))
        run_cfg = suite.run
        t0_ns, sync = _choose_start(clock, joints, prep, proc, settle_s=float(run_cfg["settle_s"]),
                                    wait_s=float(run_cfg["robot_wait_s"]))
        if any(p.poll() is not None for p in extra_procs):
            raise RuntimeError("the second mocap sensor exited before the scenario started")
        write_start_file(start_file, t0_ns)
        record.update(script_start_ns=t0_ns, sync=sync, startup_s=time.monotonic() - t_launch)
        log(f"  {scenario.name} [{law}]: script starts in {(t0_ns - time.time_ns()) * 1e-9:.2f} s "
            f"(robot speed {sync.get('path_speed', 0):.2f}, {sync['how']})")
        end_ns = t0_ns + int((record["script_duration_s"] + float(run_cfg["tail_s"])) * 1e9)
        while time.time_ns() < end_ns:
            if proc.poll() is not None:
                raise RuntimeError(f"cellguard up exited early (code {proc.returncode}); see {out / 'up.log'}")
            joints.take()
            time.sleep(0.05)
        record["status"] = "ran"
    except CellNotReady as exc:
        record.update(status="error", reason=str(exc), retry=True)
    except Exception as exc:
        record.update(status="error", reason=str(exc))
    finally:
        if session is not None:
            try:
                session.close()
            except Exception:
                pass
        for p in extra_procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            proc.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        _wait_for_services(cell_dir / "pids.json")
        for p in extra_procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        stdout.close()
        record["up_exit_code"] = proc.returncode
        record["wall_s"] = time.monotonic() - t_launch
        if record["status"] == "ran" and proc.returncode != 0:
            # The scenario ran to its end; a service slow to stop (killed at shutdown on a loaded
            # machine) does not change what was recorded, but it is said.
            tail = (out / "up.log").read_text(errors="replace")[-2000:]
            record["warning"] = f"cellguard up exited {proc.returncode}: " + " ".join(
                line for line in tail.splitlines() if "exited with errors" in line or "cannot read" in line)
            if not (cell_dir / "recording.mcap").exists() or "cannot read" in tail:
                record.update(status="error", reason=record["warning"])
        record["recording"] = str(cell_dir / "recording.mcap")
        (out / "run.json").write_text(json.dumps(record, indent=2, default=str))
    return record


def _wait_for_services(pids_path: Path, timeout_s: float = SERVICES_EXIT_S) -> None:
    """Wait until the services ``cellguard up`` started (its ``pids.json``) have exited: after
    a hung launcher is killed they get SIGTERM from the kernel (parent-death signal) and the
    recorder is still finishing its file, which must not be read before it is whole. Any left
    after ``timeout_s`` are killed."""
    try:
        pids = [int(p) for p in json.loads(pids_path.read_text()).values()]
    except (OSError, ValueError, AttributeError):
        return
    deadline = time.monotonic() + timeout_s
    while pids and time.monotonic() < deadline:
        pids = [p for p in pids if _alive(p)]
        time.sleep(0.1)
    for p in pids:
        try:
            os.kill(p, signal.SIGKILL)
        except OSError:
            pass


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except OSError:
        return False
    try:   # a zombie (exited, not yet reaped by its parent) is gone for our purpose
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


def _connect(endpoint: str, proc: subprocess.Popen, *, timeout_s: float):
    bus = BusSettings(mode="peer", connect=(endpoint,))
    joints = _Joints()
    deadline = time.monotonic() + timeout_s
    last_exc = None
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise CellNotReady(f"cellguard up exited during start-up (code {proc.returncode})")
        try:
            session = open_session(bus)
            session.declare_subscriber(key(bus.cell, bus.robot, "joints/raw"), joints.on_sample)
            session.declare_subscriber(key(bus.cell, bus.robot, "health/governor"), joints.on_health)
            joints.session = session
            joints.reset_key = key(bus.cell, bus.robot, "governor/reset")
            return session, joints
        except Exception as exc:   # the router is not listening yet
            last_exc = exc
            time.sleep(0.5)
    raise RuntimeError(f"could not join the cell's Zenoh router at {endpoint}: {last_exc}")


def _reset_governor(joints) -> str:
    try:
        for reply in joints.session.get(joints.reset_key, timeout=2.0):
            if reply.ok is not None:
                msg = pb.ResetReply()
                msg.ParseFromString(reply.ok.payload.to_bytes())
                return ("accepted" if msg.accepted else "refused") + f" ({msg.reason})"
    except Exception as exc:
        return f"failed ({exc})"
    return "unanswered"


def _choose_start(clock: ProgramClock, joints: _Joints, prep: Prepared, proc, *, settle_s: float,
                  wait_s: float) -> tuple[int, dict]:
    """Script time 0 (CLOCK_REALTIME ns): the hand arrives when the robot reaches the planned phase."""
    margin_s = 0.3                             # the mocap source polls the start file every 10 ms
    t_first = None
    deadline = None
    no_joints_deadline = time.monotonic() + wait_s + 60.0
    resets: list[str] = []
    next_reset = 0.0
    while True:
        # A fault latched before the scenario starts (start-up of a loaded cell) is reset the
        # way an operator would (``cellguard reset``), and recorded; once the script runs,
        # nothing is reset.
        with joints.lock:
            gh = joints.governor_health
        if gh and gh[0] == "FAULT" and "latched" in gh[1] and len(resets) < 3 and time.monotonic() >= next_reset:
            next_reset = time.monotonic() + 1.0
            answer = _reset_governor(joints)
            resets.append(f"latched at start-up: {gh[1]} -> reset {answer}")
            if deadline is not None:                 # the reset restarts the wait (restart hold)
                deadline = max(deadline, time.monotonic() + wait_s / 2)
        if proc.poll() is not None:
            raise CellNotReady(f"cellguard up exited (code {proc.returncode}) before the robot ran")
        if t_first is None and time.monotonic() > no_joints_deadline:
            raise CellNotReady("no joints/raw from the cell")
        for t_ns, q in joints.take():
            clock.update(t_ns * 1e-9, q)
            if t_first is None:
                t_first = time.monotonic()
                deadline = t_first + wait_s
        if t_first is not None:
            speed = clock.speed()
            if clock.running_since() >= settle_s:
                break
            # On a loaded machine stale-input faults make the robot stop and go; once half the
            # wait is over, a robot that is moving at all will do (the sync uses its speed).
            if time.monotonic() > deadline - wait_s / 2 and clock.speed(1.0) >= 0.5:
                break
            if time.monotonic() > deadline:
                raise CellNotReady(f"the robot did not run at full speed within {wait_s:g} s of its first joint "
                                   f"sample, with the person far away (path speed {clock.speed():.2f})")
        time.sleep(0.02)
    now_ns = time.time_ns()
    speed = clock.speed()
    info = {"path_speed": speed, "tau_now_s": clock.tau_s, "startup_resets": resets}
    if prep.sync_tau_s is None or speed < 0.2:
        info["how"] = "no sync (robot not running)" if prep.sync_tau_s is not None else "no sync requested"
        return now_ns + int(margin_s * 1e9), info
    tau_now = clock.tau_s + speed * max(0.0, now_ns * 1e-9 - clock.last_t_s)
    ahead_tau = (prep.sync_tau_s - tau_now) % clock.period_s
    t_arrive_ns = now_ns + int(ahead_tau / speed * 1e9)
    t0 = t_arrive_ns - int(prep.arrival_script_s * 1e9)
    while t0 < now_ns + int(margin_s * 1e9):
        t0 += int(clock.period_s / speed * 1e9)
    info["how"] = f"synchronised: robot at phase {prep.sync_tau_s:.3f} s when the hand arrives"
    info["predicted_arrival_ns"] = t0 + int(prep.arrival_script_s * 1e9)
    return t0, info
