"""Sources ``natnet``, ``vicon``, ``qualisys``, ``vrpn``, ``mock``: a real tracking system in.

Behaviour: connects through the system's client library (``tracker_backends``), checks the
body map against the rigid bodies the tracker offers (refused at start, exit 2, naming the
bad name and the names offered), then publishes one HumanPose per tracker frame with every
mapped person's segments (``tracker.PoseBuilder``: occlusion hold, frame order, tracker
time). Unknown rigid bodies appearing later are logged and counted, never used.
Inputs: the tracker. Outputs: ``human`` (HumanPose, one per tracker frame), ``health/mocap``.
Failure behaviour: no frame within ``frame_timeout_s``, a point lost beyond
``occlusion_hold_s``, or a point never seen: nothing is published (state STALE or WAITING
with the reason), the human input goes stale at the distance service, the robot stops.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from cellguard.core.body import BodyMapError, parse_body_map
from cellguard.runtime.liveliness import declare_token
from cellguard.runtime.messages import Stamper, now_ns
from cellguard.runtime.service import ServiceRuntime
from cellguard.v1 import messages_pb2 as pb
from cellguard_mocap.arm_sources import SourceError
from cellguard_mocap.tracker import PoseBuilder
from cellguard_mocap.tracker_backends import TrackerError, make_backend

COUNTER_SYNC_S = 0.2


def make_builder(settings) -> PoseBuilder:
    try:
        body_map = parse_body_map(settings.body_map, radii_m=settings.radii_m)
    except BodyMapError as exc:
        raise SourceError(str(exc)) from None
    return PoseBuilder(body_map, np.array(settings.base_from_mocap).reshape(4, 4),
                       occlusion_hold_s=settings.occlusion_hold_s, hold_speed_mps=settings.hold_speed_mps,
                       coordinate_limit_m=settings.coordinate_limit_m, envelope=settings.envelope), body_map


def _copy_counters(rt, builder: PoseBuilder) -> None:
    for name, value in builder.counters.items():   # (rt.counters is a Counter: update() would add)
        rt.counters[name] = value


def run_tracker(bus, settings, *, process=None) -> None:
    builder, body_map = make_builder(settings)
    backend = make_backend(settings)
    backend.needs_rotation = set(builder.needs_rotation)
    backend.wanted_markers = set(body_map.markers())
    try:
        backend.connect()
    except TrackerError as exc:
        raise SourceError(str(exc)) from None
    try:
        offered = backend.offered(settings.tracker_wait_s)
        try:
            body_map.check_offered(offered)
        except BodyMapError as exc:
            raise SourceError(f"{settings.source}: {exc}") from None
        _serve(bus, settings, builder, backend, process)
    finally:
        backend.close()


class FrameHandler:
    """One tracker frame -> one published HumanPose, in the library's thread (``rt``: the
    ServiceRuntime). ``__call__`` returns the CLOCK_REALTIME after the publish (0: refused)."""

    def __init__(self, rt, settings, builder: PoseBuilder, pub, stamper: Stamper):
        self.rt, self.builder, self.pub, self.stamper = rt, builder, pub, stamper
        watch = builder.watch_summary()
        self.ok_reason = f"publishing from {settings.source}" + (f"; {watch}" if watch else "")
        self.lock = threading.Lock()
        self.last_frame_s = time.monotonic()
        self.frames = 0
        # this stage's trace stamp (as add_trace makes it), serialised after the builder's payload
        self._trace = pb.HumanPose()
        self._stamp = self._trace.trace.add(stage="mocap")

    def __call__(self, frame) -> int:
        rt = self.rt
        try:
            with self.lock:
                self.last_frame_s = time.monotonic()
                self.frames += 1
                builder = self.builder
                new = builder.unknown_bodies(frame.bodies)
                if new:
                    rt.log.warning("tracker offers rigid bodies no body point uses (ignored): %s", ", ".join(new))
                res = builder.update(frame, self.stamper)
                if res.pose is None:
                    rt.count("refused_frames")
                    rt.set_state("STALE" if "lost" in res.problem else "WAITING", res.problem)
                    return 0
                stamp = self._stamp
                stamp.receive_ns = frame.receive_ns
                stamp.publish_ns = now_ns()
                self.pub.put_serialized(res.payload + self._trace.SerializeToString())   # (concatenated = merged)
                done = now_ns()
                rt.count("published")
                rt.set_state("OK", self.ok_reason)
                return done
        except Exception as exc:      # in the library's thread: stop the service, do not die silently
            rt.fail(exc)
            return 0


def _serve(bus, settings, builder: PoseBuilder, backend, process) -> None:
    source_id = settings.source_id or f"mocap/{settings.source}"
    with ServiceRuntime("mocap", bus, settings, process=process, source_id=source_id) as rt:
        pub = rt.publisher("human")
        token = declare_token(rt.session, bus, "mocap", source_id)  # noqa: F841 (kept alive)
        handler = FrameHandler(rt, settings, builder, pub, Stamper(source_id))
        watch = builder.watch_summary()
        if watch:
            rt.log.warning("%s (envelope off)", watch)
        rt.set_state("WAITING", "no tracker frame yet")
        while True:                          # frames queued during start-up, then inline
            frame = backend.get(0.0)
            if frame is None:
                break
            handler(frame)
        backend.set_sink(handler)
        timeout_s = settings.frame_timeout_s
        while rt.running:
            rt.sleep(min(timeout_s / 2, COUNTER_SYNC_S))
            with handler.lock:
                _copy_counters(rt, builder)
                rt.counters["tracker_queue_dropped"] = backend.dropped
                ids = sorted(getattr(backend, "unknown_ids", ()))
                if len(ids) != rt.counters.get("unknown_rigid_body_ids", 0):
                    rt.counters["unknown_rigid_body_ids"] = len(ids)
                    rt.log.warning("tracker sends unknown rigid body id(s) %s (not in its data descriptions; "
                                   "ignored)", ", ".join(map(str, ids)))
                silent_s = time.monotonic() - handler.last_frame_s
                if silent_s > timeout_s and rt.state != "WAITING":
                    rt.set_state("STALE", f"no frame from the tracker for {silent_s * 1000:.0f} ms")
        backend.set_sink(None)
        with handler.lock:
            _copy_counters(rt, builder)
