"""cellguard-mocap: the tracked people as segments in the robot base frame.

Behaviour: reads arm markers from a source (``sim``: a simulated person reaching into the
robot's workspace; ``replay``: a CSV; ``scripted``: a motion script synchronised with the
robot by a start file, see ``cellguard_mocap.scripted``), transforms them by ``base_from_mocap`` and publishes
the forearm (elbow -> wrist) and hand (wrist -> hand tip) segments at ``rate_hz``. Sources
``natnet``, ``vicon``, ``qualisys``, ``vrpn`` and ``mock`` take whole bodies, several people,
from a tracking system through its client library (``cellguard_mocap.tracker_source``).
Inputs: the source. Outputs: ``human`` (cellguard.v1.HumanPose), ``health/mocap``.
Failure behaviour: an unusable sample is never published (counted, logged); the distance
service then sees the human input go stale and the governor stops the robot. A CSV that
cannot be read at all exits non-zero before publishing anything.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field

import numpy as np

from cellguard.runtime.config import ConfigError, ProcessSettings, parse_service_command_line
from cellguard.runtime.liveliness import LivelinessKeyError, declare_token
from cellguard.runtime.messages import Stamper, add_trace, now_ns
from cellguard.runtime.service import ServiceRuntime
from cellguard.v1 import messages_pb2 as pb
from cellguard_mocap.arm_sources import SimulatedReach, SourceError, read_arm_csv
from cellguard_mocap.pose import build_pose
from cellguard_mocap.scripted import run_scripted
from cellguard_mocap.tracker_backends import exit_if_reader_stuck
from cellguard_mocap.tracker_source import run_tracker

IDENTITY_4X4 = tuple(float(v) for v in np.eye(4).ravel())
ARM_SOURCES = ("sim", "replay", "scripted")
TRACKER_SOURCES = ("natnet", "vicon", "qualisys", "vrpn", "mock")
# What the single-arm sources leave unwatched (said in their health reason).
ARM_NOT_WATCHED = "not watched: upper arms, the other arm, shoulders, torso, head"


@dataclass(frozen=True)
class MocapSettings:
    source: str = field(default="sim", metadata={"help": "sim | replay | scripted | natnet | vicon | qualisys | vrpn | mock"})
    rate_hz: float = field(default=500.0, metadata={"help": "publish rate, Hz (sim); replay follows the file"})
    csv: str = field(default="", metadata={"help": "marker CSV for source replay"})
    script: str = field(default="", metadata={"help": "motion script (JSON) for source scripted"})
    loop: bool = field(default=True, metadata={"help": "replay: start again at the end of the file"})
    base_from_mocap: tuple[float, ...] = field(default=IDENTITY_4X4, metadata={"help": "4x4 row-major, metres"})
    forearm_radius_m: float = 0.05      # arm sources: forearm capsule radius, m
    hand_radius_m: float = 0.065        # arm sources: hand capsule radius, m
    person_id: str = "person1"          # arm sources: the person's id in HumanPose
    source_id: str = field(default="", metadata={"help": "default mocap/<source>"})
    # ---- tracker sources (natnet, vicon, qualisys, vrpn, mock) ----
    tracker_host: str = field(default="", metadata={"help": "the tracking system's host (address)"})
    tracker_options: dict = field(default_factory=dict, metadata={
        "help": "extra libmotioncapture options, e.g. {rigid_bodies: 'rb(x,y,z,qw,qx,qy,qz);...', frequency: '360'} for mock"})
    body_map: dict = field(default_factory=dict, metadata={
        "help": "{person_id: {body point: rigid body | {rigid_body, offset_m} | {marker: set/name}}} (cellguard.core.body)"})
    radii_m: dict = field(default_factory=dict, metadata={"help": "segment radii (segment or kind: m), e.g. from calibrate-body"})
    occlusion_hold_s: float = field(default=0.1, metadata={"help": "longest hold of a lost body point, s"})
    hold_speed_mps: float = field(default=2.0, metadata={"help": "radius growth of a held point's segments (ISO 13855), m/s"})
    coordinate_limit_m: float = field(default=20.0, metadata={"help": "a coordinate beyond this (tracker frame) is refused, m"})
    envelope: bool = field(default=True, metadata={"help": "cover untracked parts by a conservative envelope"})
    connect_timeout_s: float = field(default=5.0, metadata={"help": "tracker connect timeout, s"})
    tracker_wait_s: float = field(default=1.0, metadata={"help": "libmotioncapture: how long to collect the offered names, s"})
    frame_timeout_s: float = field(default=0.05, metadata={"help": "no tracker frame for this long: state STALE, s"})
    natnet_decoder: str = field(default="natnet", metadata={"help": "natnet (the natnet package) | motioncapture"})
    natnet_local_address: str = "127.0.0.1"   # natnet: this PC's address on the tracker's network
    natnet_multicast_address: str = "239.255.42.99"   # natnet: Motive's data multicast group
    natnet_command_port: int = 1510     # natnet: Motive's command port (UDP)
    natnet_data_port: int = 1511        # natnet: Motive's data port (UDP)

    def __post_init__(self):
        if self.source not in ARM_SOURCES + TRACKER_SOURCES:
            raise ConfigError(f"source {self.source!r}: must be one of {', '.join(ARM_SOURCES + TRACKER_SOURCES)}")
        if self.source in TRACKER_SOURCES and not self.body_map:
            raise ConfigError(f"source {self.source} needs body_map ({{person_id: {{body point: rigid body}}}})")
        if self.natnet_decoder not in ("natnet", "motioncapture"):
            raise ConfigError(f"natnet_decoder {self.natnet_decoder!r}: must be natnet or motioncapture")
        if not 0.0 <= self.occlusion_hold_s <= 0.5:
            raise ConfigError(f"occlusion_hold_s {self.occlusion_hold_s}: must be within [0, 0.5] s")
        if not self.hold_speed_mps >= 2.0:
            raise ConfigError(f"hold_speed_mps {self.hold_speed_mps}: must be >= 2.0 m/s (ISO 13855 hand speed)")
        for name in ("connect_timeout_s", "tracker_wait_s", "frame_timeout_s", "coordinate_limit_m"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} {getattr(self, name)}: must be > 0")
        if self.source == "replay" and not self.csv:
            raise ConfigError("source replay needs csv")
        if self.source == "scripted" and not self.script:
            raise ConfigError("source scripted needs script")
        if not 1.0 <= self.rate_hz <= 5000.0:
            raise ConfigError(f"rate_hz {self.rate_hz}: must be within 1..5000")
        if len(self.base_from_mocap) != 16:
            raise ConfigError(f"base_from_mocap: 16 values (4x4 row-major), got {len(self.base_from_mocap)}")
        m = np.array(self.base_from_mocap).reshape(4, 4)
        r = m[:3, :3]
        if not np.all(np.isfinite(m)) or not np.allclose(m[3], [0, 0, 0, 1]) or not np.allclose(r @ r.T, np.eye(3), atol=1e-6) \
                or np.linalg.det(r) < 0:
            raise ConfigError("base_from_mocap: must be a rigid transform (rotation, translation, last row 0 0 0 1)")
        for name in ("forearm_radius_m", "hand_radius_m"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} {getattr(self, name)}: must be > 0")


def run(bus, settings: MocapSettings, *, process: ProcessSettings | None = None) -> None:
    if settings.source in TRACKER_SOURCES:      # cellguard_mocap.tracker_source (needs the tracker libraries)
        return run_tracker(bus, settings, process=process)
    if settings.source == "scripted":           # cellguard_mocap.scripted (scenario runs)
        return run_scripted(bus, settings, process=process)
    base_from_mocap = np.array(settings.base_from_mocap).reshape(4, 4)
    source_id = settings.source_id or f"mocap/{settings.source}"
    if settings.source == "replay":
        rows = read_arm_csv(settings.csv)
        duration_s = rows[-1].t_s - rows[0].t_s
    else:
        sim = SimulatedReach()
    with ServiceRuntime("mocap", bus, settings, process=process, source_id=source_id) as rt:
        pub = rt.publisher("human")
        # Announce this source for as long as the session lives: the distance service tracks
        # the live sources (hot-swappable sensors) by this token and the header source id.
        token = declare_token(rt.session, bus, "mocap", source_id)  # noqa: F841 (kept alive)
        stamper = Stamper(source_id)
        rt.set_state("OK", f"publishing from {settings.source}; {ARM_NOT_WATCHED}")
        t0 = time.monotonic()
        i = 0
        period_s = 1.0 / settings.rate_hz
        while rt.running:
            if settings.source == "sim":
                due = t0 + i * period_s
                markers = sim.at(i * period_s)
            else:
                n = len(rows)
                lap, k = divmod(i, n)
                if lap and not settings.loop:
                    rt.set_state("DONE", "replay reached the end of the file")
                    rt.sleep(0.2)
                    continue
                markers = rows[k]
                due = t0 + lap * (duration_s + period_s) + (markers.t_s - rows[0].t_s)
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.1:
                # Far behind (suspended, overloaded): skip ahead rather than burst old samples.
                rt.count("overruns")
                t0 += -delay
            stamp_ns = now_ns()
            try:
                msg = build_pose(markers, base_from_mocap, settings, stamper, stamp_ns)
            except (ValueError, FloatingPointError) as exc:
                rt.error("bad_samples", f"mocap {settings.source} sample {i}: {exc}")
                i += 1
                continue
            add_trace(msg, "mocap", stamp_ns)
            pub.put(msg)
            rt.count("published")
            i += 1


def main(argv=None) -> int:
    cmd = parse_service_command_line("mocap", MocapSettings, argv, description=__doc__.splitlines()[0])
    bus, settings = cmd.bus, cmd.settings
    code = 0
    try:
        run(bus, settings, process=cmd.process)
    except (SourceError, LivelinessKeyError) as exc:
        print(f"cellguard-mocap: {exc}", file=sys.stderr)
        code = 2
    if settings.source in TRACKER_SOURCES:
        exit_if_reader_stuck(code)
    return code


if __name__ == "__main__":
    sys.exit(main())
