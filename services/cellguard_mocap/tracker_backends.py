"""Tracking systems through their client libraries, as ``TrackerFrame`` streams.

- ``motioncapture`` (libmotioncapture's Python binding, PyPI ``motioncapture``): backends
  ``mock``, ``vicon`` (Vicon DataStream), ``qualisys`` (QTM real-time protocol), ``vrpn`` and
  ``optitrack`` (NatNet). Its Python binding hands over rigid bodies only (name, position,
  rotation) and only those tracked in the frame: no frame number, no tracker time, no
  latency, no labelled markers (the C++ library has some of these; the binding does not
  expose them). Its ``connect`` holds Python's GIL until the tracker answers (Vicon and
  OptiTrack wait for ever), so it runs under a C-level watchdog that ends the process after
  ``connect_timeout_s``; ``waitForNextFrame`` releases the GIL and runs in a reader thread.
- ``natnet`` (PyPI ``natnet``, a pure-Python NatNet client): OptiTrack Motive's NatNet stream,
  multicast, with each rigid body's tracking-valid flag, the frame number and the frame's
  timestamp (seconds, Motive's clock), and labelled markers of marker sets (a body point may
  be a marker: ``{marker: "<marker set>/<marker name>"}``). The default for ``--source natnet``.

Each backend: ``connect()``, ``offered(wait_s)`` (the rigid body names, and marker keys, the tracker offers),
``get(timeout_s)`` (the next TrackerFrame or None), ``close()``.
"""

from __future__ import annotations

import faulthandler
import os
import queue
import sys
import threading
import time

import motioncapture

from cellguard.core.body import marker_key
from cellguard.runtime.messages import now_ns
from cellguard_mocap.tracker import TrackerFrame

QUEUE_DEPTH = 64
_KEEP_ALIVE: list = []   # library objects whose reader never returned (see MotionCaptureBackend.close)


class TrackerError(RuntimeError):
    """The tracking system cannot be reached or used; the message names it."""


class _Queued:
    """Frames from the library's thread: to ``sink(frame)`` in that thread once one is set (no
    wake-up of another thread, which costs 0.1-0.3 ms here), queued until then (start-up)."""

    def __init__(self):
        self.q: queue.Queue = queue.Queue(QUEUE_DEPTH)
        self.dropped = 0
        self.sink = None
        self.wanted_markers: set[str] = set()   # marker keys (body.marker_key) the body map uses

    def set_sink(self, sink) -> None:
        """Hand every later frame to ``sink(frame)`` in the library's thread."""
        self.sink = sink

    def put(self, frame: TrackerFrame) -> None:
        sink = self.sink
        if sink is not None:
            sink(frame)
            return
        try:
            self.q.put_nowait(frame)
        except queue.Full:
            try:
                self.q.get_nowait()
                self.dropped += 1
            except queue.Empty:
                pass
            self.q.put_nowait(frame)

    def get(self, timeout_s: float) -> TrackerFrame | None:
        try:
            return self.q.get(timeout=timeout_s)
        except queue.Empty:
            return None


class MotionCaptureBackend(_Queued):
    """libmotioncapture: ``kind`` one of mock, vicon, qualisys, vrpn, optitrack."""

    def __init__(self, kind: str, options: dict[str, str], *, connect_timeout_s: float = 5.0):
        super().__init__()
        self.kind = kind
        self.options = {str(k): str(v) for k, v in options.items()}
        self.connect_timeout_s = connect_timeout_s
        self.mc = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.frames_read = 0
        self.needs_rotation: set[str] = set()   # rigid bodies whose rotation a point offset needs

    def connect(self) -> None:
        where = self.options.get("hostname", "")
        print(f"cellguard-mocap: connecting to {self.kind} {where} (libmotioncapture {motioncapture.__version__}); "
              f"the process exits if it does not answer within {self.connect_timeout_s:g} s", file=sys.stderr,
              flush=True)
        # connect() keeps the GIL: only a C-level timer can end a connect that never returns.
        faulthandler.dump_traceback_later(self.connect_timeout_s, exit=True, file=sys.stderr)
        try:
            self.mc = motioncapture.connect(self.kind, self.options)
        except RuntimeError as exc:
            raise TrackerError(f"{self.kind} at {where or '(default host)'}: {exc}") from None
        finally:
            faulthandler.cancel_dump_traceback_later()
        self._thread = threading.Thread(target=self._read, name=f"mocap-{self.kind}", daemon=True)
        self._thread.start()

    def _read(self) -> None:
        mc = self.mc
        while not self._stop.is_set():
            mc.waitForNextFrame()                  # releases the GIL while it waits
            receive_ns = now_ns()
            bodies = {}
            rot = self.needs_rotation
            for name, rb in mc.rigidBodies.items():
                x, y, z = rb.position.tolist()
                if name in rot:                    # the rotation costs 4 binding calls: only where used
                    q = rb.rotation
                    bodies[name] = (x, y, z, q.w, q.x, q.y, q.z)
                else:
                    bodies[name] = (x, y, z, 1.0, 0.0, 0.0, 0.0)
            self.frames_read += 1
            self.put(TrackerFrame(bodies, receive_ns))

    def offered(self, wait_s: float) -> set[str]:
        """Names seen in the frames of the next ``wait_s`` (libmotioncapture lists tracked bodies only)."""
        names: set[str] = set()
        end = time.monotonic() + wait_s
        while time.monotonic() < end:
            f = self.get(max(0.0, end - time.monotonic()))
            if f is not None:
                names.update(f.bodies)
        return names

    def close(self) -> None:
        """Stop the reader and free the library's object while Python still runs (freeing it at
        interpreter exit, with the reader inside waitForNextFrame, aborted the process)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)          # returns with the next frame
            if self._thread.is_alive():     # a silent tracker: leave the object to the process's end
                _KEEP_ALIVE.append(self.mc)
                return
        self.mc = None


class NatNetBackend(_Queued):
    """OptiTrack NatNet through the ``natnet`` package (multicast)."""

    def __init__(self, server: str, *, local_address: str = "127.0.0.1", multicast_address: str = "239.255.42.99",
                 command_port: int = 1510, data_port: int = 1511, connect_timeout_s: float = 5.0):
        super().__init__()
        import natnet   # local: natnet costs 0.05 s at start-up; only the natnet source uses it

        self._natnet = natnet
        self.server = server
        self.client = natnet.NatNetClient(server_ip_address=server, local_ip_address=local_address,
                                          multicast_address=multicast_address, command_port=command_port,
                                          data_port=data_port, use_multicast=True)
        self.connect_timeout_s = connect_timeout_s
        self.names: dict[int, str] = {}
        self.marker_names: dict[str, tuple[str, ...]] = {}   # marker set -> its markers, in frame order
        self._descriptions = threading.Event()
        self.unknown_ids: set[int] = set()
        self._last_modeldef_request = 0.0
        self.client.on_data_description_received_event.handlers.append(self._on_descriptions)
        self.client.on_data_frame_received_event.handlers.append(self._on_frame)

    def _on_descriptions(self, desc) -> None:
        self.marker_names = {ms.name: tuple(ms.marker_names) for ms in desc.marker_sets}
        # interned, as the builder interns the body map's: its lookups then match by identity
        self.names = {rb.id_num: sys.intern(rb.name) for rb in desc.rigid_bodies}
        self.unknown_ids -= set(self.names)
        self._descriptions.set()

    def _on_frame(self, frame) -> None:
        receive_ns = now_ns()
        if not self._descriptions.is_set():     # before the names are known: nothing to map to
            return
        names = self.names
        bodies = {}
        unknown = False
        for rb in frame.rigid_bodies:
            name = names.get(rb.id_num)
            if name is None:
                self.unknown_ids.add(rb.id_num)
                unknown = True
                continue
            if rb.tracking_valid:
                (x, y, z), (qx, qy, qz, qw) = rb.pos, rb.rot
                bodies[name] = (x, y, z, qw, qx, qy, qz)
        if self.wanted_markers:
            self._add_markers(frame.marker_sets, bodies)
        if unknown or frame.suffix.tracked_models_changed:
            t = time.monotonic()
            if t - self._last_modeldef_request > 1.0:     # ask for the new definitions, at most 1/s
                self._last_modeldef_request = t
                try:
                    self.client.request_modeldef()
                except OSError:
                    pass
        ts = frame.suffix.timestamp
        self.put(TrackerFrame(bodies, receive_ns, frame.prefix.frame_number,
                              int(round(ts * 1e9)) if ts == ts else None))

    def _add_markers(self, marker_sets, bodies: dict) -> None:
        """The labelled markers the body map uses, as bodies without orientation. A marker the
        tracker does not see is reported at (0, 0, 0) in a marker set: taken as not tracked
        (held, then stale), the safe reading of a marker that really sits at the origin."""
        wanted = self.wanted_markers
        for ms in marker_sets:
            names = self.marker_names.get(ms.model_name)
            if names is None:
                continue
            for name, (x, y, z) in zip(names, ms.marker_pos_list):
                key = marker_key(ms.model_name, name)
                if key in wanted and (x != 0.0 or y != 0.0 or z != 0.0):
                    bodies[key] = (x, y, z, 1.0, 0.0, 0.0, 0.0)

    def connect(self) -> None:
        try:
            self.client.connect(timeout=self.connect_timeout_s)
        except TimeoutError:
            raise TrackerError(f"natnet server {self.server}: no answer to NAT_CONNECT within "
                               f"{self.connect_timeout_s:g} s") from None
        except OSError as exc:
            raise TrackerError(f"natnet server {self.server}: {exc}") from None
        self.client.request_modeldef()
        self.client.run_async()
        if not self._descriptions.wait(self.connect_timeout_s):
            self.close()
            raise TrackerError(f"natnet server {self.server}: no data descriptions within {self.connect_timeout_s:g} s")

    def offered(self, wait_s: float) -> set[str]:
        return set(self.names.values()) | {marker_key(ms, m) for ms, names in self.marker_names.items()
                                           for m in names}

    def close(self) -> None:
        try:
            self.client.shutdown()
        except OSError:
            pass


def exit_if_reader_stuck(code: int) -> None:
    """Leave at once (os._exit) when a library reader is still blocked in its wait: freeing the
    library at interpreter exit would abort the process instead of exiting with ``code``."""
    if _KEEP_ALIVE:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


SOURCES = ("natnet", "vicon", "qualisys", "vrpn", "mock")


def make_backend(settings) -> object:
    """The backend for ``settings.source`` (one of SOURCES)."""
    host = settings.tracker_host
    opts = dict(settings.tracker_options)
    timeout = settings.connect_timeout_s
    if settings.source == "natnet":
        if settings.natnet_decoder == "motioncapture":
            opts.setdefault("hostname", host or "127.0.0.1")
            opts.setdefault("interface_ip", settings.natnet_local_address)
            opts.setdefault("port_command", str(settings.natnet_command_port))
            return MotionCaptureBackend("optitrack", opts, connect_timeout_s=timeout)
        return NatNetBackend(host or "127.0.0.1", local_address=settings.natnet_local_address,
                             multicast_address=settings.natnet_multicast_address,
                             command_port=settings.natnet_command_port, data_port=settings.natnet_data_port,
                             connect_timeout_s=timeout)
    if host:
        opts.setdefault("hostname", host)
    return MotionCaptureBackend(settings.source, opts, connect_timeout_s=timeout)
