"""Source ``scripted``: a person following a motion script, synchronised with the robot.

Behaviour: reads a motion script (JSON, ``cellguard_mocap.motion``; base frame). Until
the script's ``start_file`` exists it publishes the script's start pose; the file holds the
CLOCK_REALTIME (ns) of script time 0, chosen by the scenario runner so the person meets the
robot where the scenario wants. Every sample is the script evaluated at its own stamp (so a
published pose is the truth at its stamp, plus the script's ``offset_m``). Inside a
``dropouts`` window nothing is published (the token stays: a live sensor gone silent). After
the ``active`` window ends the source withdraws its liveliness token and falls silent (a
sensor swapped out); before it begins it publishes nothing (a sensor joining).
Inputs: the script file and its start file. Outputs: ``human`` (HumanPose), ``health/mocap``.
Failure behaviour: an unreadable script exits 2 before publishing anything; a start file that
cannot be parsed is an error (counted, logged) and the start pose is held.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time

import numpy as np

from cellguard.runtime.liveliness import declare_token
from cellguard.runtime.messages import Stamper, add_trace, now_ns
from cellguard.runtime.service import ServiceRuntime
from cellguard_mocap.arm_sources import SourceError
from cellguard_mocap.motion import ArmScript, ScriptError
from cellguard_mocap.pose import build_pose

START_POLL_S = 0.01


def load_script(path: str) -> ArmScript:
    """The script at ``path``; SourceError naming the file and field when unusable."""
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except OSError as exc:
        raise SourceError(f"{path}: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise SourceError(f"{path}:{exc.lineno}: not JSON: {exc.msg}") from None
    try:
        return ArmScript.from_dict(data)
    except ScriptError as exc:
        raise SourceError(f"{path}: {exc}") from None


def read_start_ns(path: str) -> int | None:
    """CLOCK_REALTIME ns of script time 0, or None while the file does not exist."""
    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read().strip()
    except FileNotFoundError:
        return None
    return int(text)


def run_scripted(bus, settings, *, process=None) -> None:
    script = load_script(settings.script)
    start_file = script.data.get("start_file", "")
    # The published segments are the script's own arm (the truth uses the same radii).
    settings = dataclasses.replace(settings, forearm_radius_m=script.arm["forearm_radius_m"],
                                   hand_radius_m=script.arm["hand_radius_m"])
    identity = np.eye(4)              # scripts are in the robot base frame
    source_id = settings.source_id or "mocap/scripted"
    with ServiceRuntime("mocap", bus, settings, process=process, source_id=source_id) as rt:
        pub = rt.publisher("human")
        token = declare_token(rt.session, bus, "mocap", source_id)
        stamper = Stamper(source_id)
        rt.set_state("OK", "holding the start pose until the start file appears" if start_file
                     else "publishing from script time 0 = now")
        start_ns = None if start_file else now_ns()
        next_poll = 0.0
        period_s = 1.0 / settings.rate_hz
        t_next = time.monotonic()
        withdrawn = False
        while rt.running:
            now_mono = time.monotonic()
            if start_ns is None and now_mono >= next_poll:
                next_poll = now_mono + START_POLL_S
                try:
                    start_ns = read_start_ns(start_file)
                except (ValueError, OSError) as exc:
                    rt.error("bad_start_file", f"{start_file}: {exc}")
                if start_ns is not None:
                    rt.set_state("OK", f"script started at {start_ns} ns")
                    rt.log.info("script time 0 = %d ns (CLOCK_REALTIME)", start_ns)
            stamp_ns = now_ns()
            t_s = -1.0 if start_ns is None else (stamp_ns - start_ns) * 1e-9
            active = script.data.get("active")
            if active is not None and t_s >= float(active[1]) and not withdrawn:
                token.undeclare()
                withdrawn = True
                rt.set_state("DONE", f"sensor withdrawn at script time {t_s:.3f} s")
            markers = None if withdrawn else script.published_at(t_s)
            if markers is not None:
                try:
                    msg = build_pose(markers, identity, settings, stamper, stamp_ns)
                except (ValueError, FloatingPointError) as exc:
                    rt.error("bad_samples", f"mocap scripted at {t_s:.3f} s: {exc}")
                else:
                    add_trace(msg, "mocap", stamp_ns)
                    pub.put(msg)
                    rt.count("published")
            elif not withdrawn and t_s >= 0:
                rt.count("dropped_by_script")
            t_next += period_s
            delay = t_next - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.1:
                rt.count("overruns")
                t_next = time.monotonic()
        if not withdrawn:
            token.undeclare()


def write_start_file(path: str, start_ns: int) -> None:
    """Write script time 0 atomically (the mocap source polls for the file)."""
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w", encoding="utf-8") as fh:
        fh.write(f"{int(start_ns)}\n")
    os.replace(tmp, path)
