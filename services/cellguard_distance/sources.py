"""Live human sources and their conservative fusion (hot-swappable motion capture).

Behaviour: every mocap service announces itself with a liveliness token
(``alive/mocap/<source_id>``, see :mod:`cellguard.runtime.liveliness`) and stamps its poses with the
same ``source_id``. The tracker keeps the newest pose of each source and hands the distance
computation one pose that is the *union* of the segments of every source in use, stamped with
the *oldest* of their stamps. The minimum distance to a union of capsules is the minimum over
the sources, so two sources on the same person give the smaller separation, and the age checks
see the stalest input: fusion never makes the robot faster than the most pessimistic source.

Which sources are in use:
- an announced source (token present) once it has published: always, fresh or not. A live
  sensor that has gone silent is a doubt (its stale stamp makes the separation invalid, so the
  robot stops) until its token goes: at once when the service exits or its connection closes,
  after a Zenoh lease when it is frozen or cut off;
- an announced source that has not published yet: not yet (a sensor joining does not stop the
  robot);
- a source whose token went away: never again (its last pose is dropped at once), until it
  announces itself again;
- a source that never announced itself (an older mocap, a replay tool): while its pose is
  fresh; once stale it is dropped if another source is fresh, otherwise it stays (and its age
  stops the robot, as with a single source).

Losing the last source gives no pose and the reason, so the separation is invalid and the
robot stops.
"""

from __future__ import annotations

from dataclasses import dataclass

from cellguard.v1 import messages_pb2 as pb


@dataclass
class _Entry:
    pose: pb.HumanPose
    receive_ns: int


class HumanSources:
    """The newest pose of each human source, liveliness of each, and the fused pose (no bus here)."""

    def __init__(self, *, age_limit_s: float):
        self.age_limit_ns = int(age_limit_s * 1e9)
        self.announced: set[str] = set()
        self.entries: dict[str, _Entry] = {}
        self.last_left = ""
        self.joins = 0
        self.leaves = 0

    # ---- inputs ----
    def set_alive(self, source_id: str, alive: bool) -> bool:
        """A liveliness change; True if the set of announced sources changed."""
        if alive:
            if source_id in self.announced:
                return False
            self.announced.add(source_id)
            self.joins += 1
            return True
        was = source_id in self.announced
        self.announced.discard(source_id)
        dropped = self.entries.pop(source_id, None) is not None
        if was or dropped:
            self.leaves += 1
            self.last_left = source_id
            return True
        return False

    def add_pose(self, pose: pb.HumanPose, receive_ns: int) -> None:
        self.entries[pose.header.source_id] = _Entry(pose, receive_ns)

    # ---- output ----
    def in_use(self, now_ns: int) -> list[str]:
        """Source ids whose poses are fused now (sorted)."""
        fresh_unannounced = False
        keep, stale_unannounced = [], []
        for source, e in self.entries.items():
            if source in self.announced:
                keep.append(source)
            elif now_ns - e.pose.header.stamp_ns <= self.age_limit_ns:
                keep.append(source)
                fresh_unannounced = True
            else:
                stale_unannounced.append(source)
        fresh_any = fresh_unannounced or any(
            now_ns - self.entries[s].pose.header.stamp_ns <= self.age_limit_ns for s in keep)
        if stale_unannounced and fresh_any:
            for source in stale_unannounced:       # faded out: another source covers the person
                del self.entries[source]
        else:
            keep += stale_unannounced
        return sorted(keep)

    def fused(self, now_ns: int) -> tuple[pb.HumanPose | None, str]:
        """(pose, "") with the union of the segments in use and the oldest stamp, or (None, reason)."""
        sources = self.in_use(now_ns)
        if not sources:
            if self.announced:
                return None, f"live human sources {sorted(self.announced)} have not published yet"
            if self.last_left:
                return None, f"no live human source (last one left: {self.last_left})"
            return None, "no human pose yet"
        if len(sources) == 1:
            return self.entries[sources[0]].pose, ""
        poses = [self.entries[s].pose for s in sources]
        oldest = min(poses, key=lambda p: p.header.stamp_ns)
        msg = pb.HumanPose(person_id=oldest.person_id)
        msg.header.CopyFrom(oldest.header)
        msg.trace.extend(oldest.trace)
        for p in poses:
            for sg in p.segments:
                seg = msg.segments.add()
                seg.CopyFrom(sg)
                if not seg.person_id:           # keep whose segment it is across the union
                    seg.person_id = p.person_id
        return msg, ""


class HumanSourceTracker:
    """HumanSources fed from a LiveSet, with the service's logging and counters.

    ``rt`` is the ServiceRuntime (``log``, ``count``, ``counters``); ``live`` a
    :class:`cellguard.runtime.liveliness.LiveSet` of role ``mocap``.
    """

    def __init__(self, live, rt, *, age_limit_s: float):
        self.live = live
        self.rt = rt
        self.sources = HumanSources(age_limit_s=age_limit_s)
        self._version = -1

    def on_pose(self, pose: pb.HumanPose, receive_ns: int, now_ns: int) -> tuple[pb.HumanPose | None, str]:
        self.sources.add_pose(pose, receive_ns)
        return self.sources.fused(now_ns)

    def poll(self) -> bool:
        """Apply liveliness changes seen since the last call; True if the sources changed."""
        if self.live.version == self._version:
            return False
        self._version = self.live.version
        changed = False
        for ev in self.live.take_events():
            if self.sources.set_alive(ev.source_id, ev.alive):
                changed = True
                self.rt.log.info("human source %s %s; live sources: %s", ev.source_id,
                                 "joined" if ev.alive else "left", sorted(self.sources.announced) or "none")
                self.rt.count("source_joins" if ev.alive else "source_leaves")
        self.rt.counters["live_sources"] = len(self.sources.announced)
        return changed

    def fused(self, now_ns: int) -> tuple[pb.HumanPose | None, str]:
        return self.sources.fused(now_ns)

    def close(self) -> None:
        self.live.close()
