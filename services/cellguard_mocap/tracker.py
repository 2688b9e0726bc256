"""Tracker frames -> HumanPose: the body map, occlusion hold, frame order and the tracker's clock.

Pure (no bus, no sockets): the backends (``tracker_backends``) turn what a tracking system's
client library hands over into ``TrackerFrame`` objects; ``PoseBuilder.update`` turns each into
one HumanPose holding every mapped person's segments (``Segment.person_id``), or None and the
reason it must not be published.

Rules (the safe outcome of each doubt):
- Frame order: a frame number equal to the last one is a duplicate, a smaller one (by at most
  ``RESTART_GAP_FRAMES``) a reordered frame: both dropped and counted. A frame number further
  back is a tracker restart: counted, logged, order and clock estimate start again.
- A body point missing from a frame, or with a NaN, infinite or out-of-range coordinate
  (|x|, |y| or |z| over ``coordinate_limit_m`` in the tracker frame), is *held* at its last
  position; every segment using it grows by ``hold_speed_mps`` (ISO 13855 hand speed, 2.0
  m/s) x its age (since it was last tracked, by our receive clock or by the tracker's frame
  time where it reports one, whichever is longer). Counted per point (``held_frames.<person>.<point>``; ``bad_points...`` for
  NaN / out-of-range). Past ``occlusion_hold_s`` the frame is refused (counted
  ``stale_frames.<person>.<point>``): nothing is published, the human input goes stale at
  the distance service and the robot stops. A point never seen yet refuses the frame too.
- The tracker's clock: where a frame carries a tracker time, the offset to CLOCK_REALTIME is
  the smallest (receive - tracker time) over the last ``OFFSET_WINDOW`` frames (the fastest
  recent frame taken as zero transport delay; a window, so clock drift is followed). The
  header carries ``sensor_stamp_ns = tracker time + offset`` and the offset used.
"""

from __future__ import annotations

import math
import operator
import sys
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import NamedTuple

from cellguard.core.body import (
    HIP_CENTRE,
    SEGMENTS,
    BodyMap,
    envelope_anchor,
    envelope_reach_m,
)
from cellguard.v1 import messages_pb2 as pb
from cellguard_mocap.fixed_layout import FixedDoubleLayout

RESTART_GAP_FRAMES = 100
OFFSET_WINDOW = 1024
ENVELOPE_SEGMENT = "envelope"


class TrackerFrame(NamedTuple):
    """One frame as a backend received it (a named tuple: made per frame, and a frozen
    dataclass took 2 us to build, a fifth of a backend's own work).

    bodies: rigid body name -> (x, y, z, qw, qx, qy, qz), metres, tracker frame; only the bodies
        the tracker tracked in this frame. frame_number: the tracker's own counter (None when the
        library gives none). sensor_time_ns: the frame's time in the tracker's clock (None: not
        reported). receive_ns: CLOCK_REALTIME when the frame reached us.
    """

    bodies: Mapping[str, tuple]
    receive_ns: int
    frame_number: int | None = None
    sensor_time_ns: int | None = None


class FrameOrder:
    """Accepts increasing frame numbers; says 'ok', 'duplicate', 'reordered' or 'restart'."""

    def __init__(self, restart_gap_frames: int = RESTART_GAP_FRAMES):
        self.gap = restart_gap_frames
        self.last: int | None = None

    def check(self, frame_number: int | None) -> str:
        if frame_number is None:
            return "ok"
        last = self.last
        if last is None or frame_number > last:
            self.last = frame_number
            return "ok"
        if frame_number == last:
            return "duplicate"
        if last - frame_number <= self.gap:
            return "reordered"
        self.last = frame_number
        return "restart"


class ClockOffset:
    """Windowed minimum of (receive_ns - sensor_time_ns): the tracker-to-CLOCK_REALTIME offset."""

    def __init__(self, window: int = OFFSET_WINDOW):
        self.window = window
        self._q: deque = deque()     # (index, value), values increasing: the front is the minimum
        self._i = 0

    def reset(self) -> None:
        self._q.clear()

    def update(self, receive_ns: int, sensor_time_ns: int) -> int:
        v = receive_ns - sensor_time_ns
        q = self._q
        while q and q[-1][1] >= v:
            q.pop()
        q.append((self._i, v))
        while q[0][0] <= self._i - self.window:
            q.popleft()
        self._i += 1
        return q[0][1]


@dataclass(slots=True)
class _Point:
    person: str
    name: str
    rigid_body: str
    offset: tuple
    has_offset: bool
    at: int                   # where its x, y, z sit in PoseBuilder._src
    seen_ns: int = 0          # receive time of the frame it was last tracked in (0: never)
    seen_sensor_ns: int = -1  # tracker time of that frame (-1: none reported)
    # counter names, made once (not formatted per frame)
    bad_counter: str = ""
    held_counter: str = ""
    stale_counter: str = ""


@dataclass(slots=True)
class _Seg:
    person: str
    name: str
    a: list                   # the _Point objects averaged into end a (one, or the hips)
    b: list
    radius_m: float
    at_radius: int = 0        # where its radius_m and then hold_age_s sit in PoseBuilder._src


class BuildResult(NamedTuple):
    """payload: the HumanPose serialised (without its trace), or None and ``problem``."""

    payload: bytes | None
    problem: str = ""

    @property
    def pose(self) -> pb.HumanPose | None:
        """The payload decoded (a new message each time)."""
        return None if self.payload is None else pb.HumanPose.FromString(self.payload)


class PoseBuilder:
    """Turns TrackerFrames into HumanPoses for every person of a BodyMap (see the module doc).

    Per frame it writes numbers into one flat list (``_src``: each point's x, y, z in the base
    frame, each hip centre's, each envelope's top z, then each segment's radius and hold age
    while a point is held) and packs the ones each segment needs, picked by indices made at
    start, into the segments' fixed encoding (``fixed_layout``: one layout for a frame with every
    point tracked, where each radius is its base and no hold age is sent, as protobuf sends them,
    and one with radii and hold ages); the header is protobuf's own.
    """

    def __init__(self, body_map: BodyMap, base_from_mocap, *, occlusion_hold_s: float = 0.1,
                 hold_speed_mps: float = 2.0, coordinate_limit_m: float = 20.0, envelope: bool = True,
                 restart_gap_frames: int = RESTART_GAP_FRAMES):
        m = [[float(v) for v in row] for row in base_from_mocap]
        self.r = (m[0][0], m[0][1], m[0][2], m[1][0], m[1][1], m[1][2], m[2][0], m[2][1], m[2][2])
        self.t = (m[0][3], m[1][3], m[2][3])
        self.hold_ns = int(occlusion_hold_s * 1e9)
        self.hold_speed_mps = hold_speed_mps
        self.limit_m = coordinate_limit_m
        self.order = FrameOrder(restart_gap_frames)
        self.offset = ClockOffset()
        self.counters: dict[str, int] = {}
        self.points: list[_Point] = []
        self.segs: list[_Seg] = []
        self.not_watched: dict[str, tuple[str, ...]] = {}
        # names interned, as the natnet backend interns the tracker's: lookups then match by identity
        self.mapped_bodies = {sys.intern(n) for n in body_map.rigid_bodies()}
        self.unknown_seen: set[str] = set()
        for person in body_map.people:
            pts = {}
            for name, src in person.points:
                p = _Point(person.person_id, name, sys.intern(src.rigid_body), src.offset_m, src.has_offset,
                           at=3 * len(self.points), bad_counter=f"bad_points.{person.person_id}.{name}",
                           held_counter=f"held_frames.{person.person_id}.{name}",
                           stale_counter=f"stale_frames.{person.person_id}.{name}")
                pts[name] = p
                self.points.append(p)
            hips = [pts[h] for h in ("left_hip", "right_hip") if h in pts]
            radii = dict(person.radii_m)
            for s in person.segments:
                a, b = SEGMENTS[s]
                ends = [hips if e == HIP_CENTRE else [pts[e]] for e in (a, b)]
                self.segs.append(_Seg(person.person_id, s, ends[0], ends[1], radii[s]))
            self.not_watched[person.person_id] = person.not_watched()
            if envelope:
                anchor = envelope_anchor(person)
                if anchor is not None:
                    end = hips if anchor == HIP_CENTRE else [pts[anchor]]
                    self.segs.append(_Seg(person.person_id, ENVELOPE_SEGMENT, end, end, envelope_reach_m(anchor)))
                    self.not_watched[person.person_id] = ()
        self.needs_rotation = {p.rigid_body for p in self.points if p.has_offset}
        self._place_numbers()
        self._tracked_layout = self._segments_layout(held=False)   # every point tracked: the usual frame
        self._held_layout = self._segments_layout(held=True)
        self._head = pb.HumanPose()        # header and person_id, serialised by protobuf per frame
        people = {s.person for s in self.segs}
        self._head.person_id = next(iter(people)) if len(people) == 1 else ""

    def _place_numbers(self) -> None:
        """Lay out ``_src`` and the indices each segment's values are picked by, in the order of
        the layouts' slots: a's x, y, z, b's x, y, z (then radius_m, hold_age_s while held)."""
        n = 3 * len(self.points)
        self._hip_centres: list[tuple[int, int, int]] = []     # (at, at of one hip, at of the other)
        self._envelope_tops: list[tuple[int, int]] = []        # (at of the top's z, at of the anchor)
        centre_at: dict[int, int] = {}                         # id of a hips list -> at of its centre

        def at_of(end: list) -> int:
            nonlocal n
            if len(end) == 1:
                return end[0].at
            if id(end) not in centre_at:
                centre_at[id(end)] = n
                self._hip_centres.append((n, end[0].at, end[1].at))
                n += 3
            return centre_at[id(end)]

        ends, held = [], []
        for s in self.segs:
            a = at_of(s.a)
            if s.a is s.b:                 # envelope: a sphere (1 mm capsule) from a to a + 1 mm in z
                self._envelope_tops.append((n, a))
                seg_ends = [a, a + 1, a + 2, a, a + 1, n]
                n += 1
            else:
                b = at_of(s.b)
                seg_ends = [a, a + 1, a + 2, b, b + 1, b + 2]
            s.at_radius = n
            ends += seg_ends
            held += seg_ends + [n, n + 1]
            n += 2
        self._src = [0.0] * n
        self._pick_tracked = operator.itemgetter(*ends)
        self._pick_held = operator.itemgetter(*held)

    def _segments_layout(self, *, held: bool) -> FixedDoubleLayout:
        """Every segment with its name, person and base radius; its ends in the layout's slots,
        and its radius_m and hold_age_s too when ``held`` (else the base radius and no hold)."""
        proto = pb.HumanPose()
        slots = []
        for s in self.segs:
            seg = proto.segments.add(name=s.name, person_id=s.person, base_radius_m=s.radius_m,
                                     radius_m=s.radius_m, shape=pb.Segment.CAPSULE)
            slots += [(seg.a, "x"), (seg.a, "y"), (seg.a, "z"), (seg.b, "x"), (seg.b, "y"), (seg.b, "z")]
            if held:
                slots += [(seg, "radius_m"), (seg, "hold_age_s")]
        return FixedDoubleLayout(proto, slots)

    # ---------------------------------------------------------------- helpers
    def _count(self, name: str, n: int = 1) -> None:
        self.counters[name] = self.counters.get(name, 0) + n

    def watch_summary(self) -> str:
        """'' when every part of every person is watched (tracked or enveloped), else which are not."""
        parts = [f"{p}: {', '.join(s)}" for p, s in self.not_watched.items() if s]
        return "not watched: " + "; ".join(parts) if parts else ""

    def unknown_bodies(self, names) -> list[str]:
        """Rigid bodies in a frame that no body point uses and that were not seen before."""
        if self.mapped_bodies.issuperset(names):
            return []
        new = [n for n in names if n not in self.mapped_bodies and n not in self.unknown_seen]
        self.unknown_seen.update(new)
        if new:
            self._count("unknown_rigid_bodies", len(new))
        return new

    # ---------------------------------------------------------------- one frame
    def update(self, frame: TrackerFrame, stamper, build_ns: int | None = None) -> BuildResult:
        """The pose for this frame (stamped by ``stamper`` at ``frame.receive_ns``) or (None, why)."""
        verdict = self.order.check(frame.frame_number)
        if verdict != "ok":
            if verdict == "restart":
                self._count("tracker_restarts")
                self.offset.reset()
            else:
                self._count(f"{verdict}_frames")
                return BuildResult(None, f"frame {frame.frame_number} {verdict} (last {self.order.last})")
        held = self._track_points(frame)
        if isinstance(held, str):
            return BuildResult(None, held)
        self._derived_points()
        if held:
            self._grow_radii(held)
            segments = self._held_layout.encode(self._pick_held(self._src))
        else:
            segments = self._tracked_layout.encode(self._pick_tracked(self._src))
        head = self._head
        stamper.stamp(head, frame.receive_ns)
        h = head.header
        if frame.sensor_time_ns is not None:
            off = self.offset.update(frame.receive_ns, frame.sensor_time_ns)
            h.sensor_offset_ns = off
            h.sensor_stamp_ns = frame.sensor_time_ns + off
        else:
            h.sensor_offset_ns = h.sensor_stamp_ns = 0
        return BuildResult(head.SerializeToString() + segments)

    def _track_points(self, frame: TrackerFrame) -> dict[int, float] | str:
        """Each point into ``_src`` (base frame), or held; the held points' hold ages (s) by
        their place in ``_src``, or why the frame is refused."""
        now = frame.receive_ns
        sensor = frame.sensor_time_ns if frame.sensor_time_ns is not None else -1
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = self.r
        t0, t1, t2 = self.t
        lim = self.limit_m
        src = self._src
        bodies = frame.bodies
        held: dict[int, float] = {}
        for p in self.points:
            v = bodies.get(p.rigid_body)
            if v is not None:
                x, y, z = v[0], v[1], v[2]
                if p.has_offset:
                    ox, oy, oz = _rotate(v[3], v[4], v[5], v[6], p.offset)
                    x, y, z = x + ox, y + oy, z + oz
                # NaN fails every comparison: `abs(x) <= lim` is False for NaN, inf and out of range
                if abs(x) <= lim and abs(y) <= lim and abs(z) <= lim:
                    at = p.at
                    src[at] = r0 * x + r1 * y + r2 * z + t0
                    src[at + 1] = r3 * x + r4 * y + r5 * z + t1
                    src[at + 2] = r6 * x + r7 * y + r8 * z + t2
                    p.seen_ns = now
                    p.seen_sensor_ns = sensor
                    continue
                self._count(p.bad_counter)
            if p.seen_ns == 0:
                return f"{p.person} {p.name} ({p.rigid_body!r}) not tracked yet"
            # The age by our clock and by the tracker's, whichever is longer: frames held back on
            # their way and then delivered together must not shorten a hold the tracker timed.
            age_ns = now - p.seen_ns
            if sensor >= 0 and p.seen_sensor_ns >= 0 and sensor - p.seen_sensor_ns > age_ns:
                age_ns = sensor - p.seen_sensor_ns
            if age_ns > self.hold_ns:
                self._count(p.stale_counter)
                return (f"{p.person} {p.name} ({p.rigid_body!r}) lost for {age_ns / 1e6:.0f} ms "
                        f"(occlusion_hold_s {self.hold_ns / 1e9:g} s)")
            held[p.at] = age_ns * 1e-9
            self._count(p.held_counter)
        return held

    def _derived_points(self) -> None:
        """Hip centres (the mean of the two hips) and envelope tops (the anchor + 1 mm in z)."""
        src = self._src
        for at, h1, h2 in self._hip_centres:
            src[at] = (src[h1] + src[h2]) / 2
            src[at + 1] = (src[h1 + 1] + src[h2 + 1]) / 2
            src[at + 2] = (src[h1 + 2] + src[h2 + 2]) / 2
        for at, anchor in self._envelope_tops:
            src[at] = src[anchor + 2] + 1e-3

    def _grow_radii(self, held: dict[int, float]) -> None:
        """Each segment's hold age (the oldest of its points') and its radius grown by it."""
        src, speed = self._src, self.hold_speed_mps
        for s in self.segs:
            age = max(held.get(p.at, 0.0) for p in (*s.a, *s.b))
            src[s.at_radius] = s.radius_m + speed * age
            src[s.at_radius + 1] = age


def _rotate(qw, qx, qy, qz, v):
    """v rotated by the unit quaternion (qw, qx, qy, qz); a quaternion of zero length gives NaN."""
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    if not n > 0.0:
        return math.nan, math.nan, math.nan
    qw, qx, qy, qz = qw / n, qx / n, qy / n, qz / n
    vx, vy, vz = v
    # t = 2 q_vec x v; v' = v + qw t + q_vec x t
    tx = 2.0 * (qy * vz - qz * vy)
    ty = 2.0 * (qz * vx - qx * vz)
    tz = 2.0 * (qx * vy - qy * vx)
    return (vx + qw * tx + (qy * tz - qz * ty),
            vy + qw * ty + (qz * tx - qx * tz),
            vz + qw * tz + (qx * ty - qy * tx))
