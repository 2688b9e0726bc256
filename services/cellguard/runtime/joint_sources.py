"""Where the robot's joint angles come from, at what rate, and the age limits that follows.

The one place for these facts. Three sources are known:

- ``cellguard``: our RAPID background task (rapid/) or the emulator: JOINT_POSITION over the
  controller TCP link every 8 ms, next to the speed path.
- ``abb_driver``: an unmodified ROS-Industrial abb_driver state server (``ROS_stateServer.mod``):
  JOINT_POSITION then ROBOT_STATUS every ``update_rate`` = 0.10 s on TCP port 11002, with
  ``sequence_id`` 0 in every frame. Joints only: there is no speed path.
- ``egm``: ABB Externally Guided Motion position streaming (feedback only): one UDP datagram
  (protobuf ``EgmRobot``) every ``\\SampleRate`` ms, 4 ms at the fastest (250 Hz).

Age limits follow the source's period: a sample may be at most half a period late before the
joints count as stale, and never less than the cell's 50 ms (:data:`BASE_AGE_LIMIT_S`):
``age_limit_s = max(0.05, 1.5 * period_s)``. At 8 ms and 4 ms that is the usual 50 ms; at
abb_driver's 100 ms it is 150 ms, so the robot pose the monitor works with may be up to
150 ms old (at 1.5 m/s, 0.22 m of robot motion it has not seen), and the governor's reaction
budget, which includes the largest input age limit, grows from 0.605 s to 0.705 s. A 10 Hz
source makes the monitor slower and more conservative; it never makes it accept older data
than its own rate explains.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

BASE_AGE_LIMIT_S: Final = 0.05
"""The cell's age limit for every input (50 ms), the floor of a derived one."""
LATE_PERIODS: Final = 1.5
"""A joint sample may arrive up to half a period late before the joints are stale."""


@dataclass(frozen=True, slots=True)
class JointSource:
    name: str
    transport: str
    """``tcp`` (the controller link) or ``udp`` (EGM datagrams)."""
    period_s: float
    """Nominal period of the controller's joint stream, seconds."""
    speed_path: bool
    """True when the same link carries cellguard's speed commands to the controller."""
    default_port: int
    description: str

    @property
    def age_limit_s(self) -> float:
        """Oldest joint sample accepted as current, seconds (derived from the period)."""
        return age_limit_for_period_s(self.period_s)


def age_limit_for_period_s(period_s: float) -> float:
    """``max(BASE_AGE_LIMIT_S, LATE_PERIODS * period_s)``, rounded to the millisecond."""
    if not period_s > 0:
        raise ValueError(f"period_s {period_s!r}: must be > 0")
    return round(max(BASE_AGE_LIMIT_S, LATE_PERIODS * period_s), 3)


CELLGUARD: Final = JointSource(
    "cellguard", "tcp", 0.008, True, 11300,
    "cellguard's RAPID background task (or the emulator): joints every 8 ms and the speed path")
ABB_DRIVER: Final = JointSource(
    "abb_driver", "tcp", 0.10, False, 11002,
    "unmodified ROS-Industrial abb_driver state server: joints at 10 Hz, seq 0, no speed path")
EGM: Final = JointSource(
    "egm", "udp", 0.004, False, 6510,
    "ABB EGM position streaming, feedback only: EgmRobot datagrams at up to 250 Hz")

SOURCES: Final[dict[str, JointSource]] = {s.name: s for s in (CELLGUARD, ABB_DRIVER, EGM)}


def joint_source(name: str) -> JointSource:
    try:
        return SOURCES[name]
    except KeyError:
        raise ValueError(f"joints source {name!r}: must be one of {sorted(SOURCES)}") from None


def service_args(name: str, *, period_s: float | None = None) -> dict[str, list[str]]:
    """The flags each service needs for this joints source (``cellguard up --joints-source``).

    ``period_s`` overrides the source's nominal period (e.g. an EGM ``\\SampleRate`` of 8 ms).
    The gateway's protocol and joints source, and the age limits of joints, distance and
    governor, all from the one period.
    """
    source = joint_source(name)
    limit_s = age_limit_for_period_s(period_s or source.period_s)
    age = str(limit_s)
    gateway = ["--joints-stale-s", age]
    if source is ABB_DRIVER:
        gateway += ["--protocol", "abb_driver"]
    elif source is EGM:
        gateway += ["--joints-source", "egm"]
    return {
        "abb-gateway": gateway,
        "joints": ["--age-limit-s", age],
        "distance": ["--robot-age-limit-s", age],
        "governor": ["--robot-age-limit-s", age],
    }
