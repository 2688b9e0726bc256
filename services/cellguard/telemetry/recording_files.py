"""Where recordings live on disk: segment names, which files one recording is, retention.

The recorder never reopens a file it or an earlier run wrote. Each start of the recorder is a
*run*, named by its start time (UTC, ms); a run is split into numbered *segments*::

    recording-20261218T103612.345Z-0001.mcap   workspace-20261218T103612.345Z-0001.rrd
    recording-20261218T103612.345Z-0002.mcap   workspace-20261218T103612.345Z-0002.rrd

Names sort in time order. ``recording.mcap`` and ``workspace.rrd`` are symbolic links to the
newest segment of the newest run (kept for the tools and people that open them by name).

What a path given to a reader (``cellguard report``) stands for (``recording_paths``):
a folder: every segment of its newest run; the link ``recording.mcap``: every segment of the
run it points into; any other file: that file alone; several paths: each in turn.

Retention (``prune``) deletes whole segment files, oldest first, never one that is open.
Pure file logic: no bus, no MCAP.
"""

from __future__ import annotations

import os
import re
import time
from dataclasses import dataclass

RECORDING_LINK = "recording.mcap"
WORKSPACE_LINK = "workspace.rrd"
KINDS = {"recording": ".mcap", "workspace": ".rrd"}
SEGMENT_RE = re.compile(r"^(?P<kind>recording|workspace)-(?P<run>\d{8}T\d{6}\.\d{3}Z)-(?P<index>\d{4,})"
                        r"\.(?P<ext>mcap|rrd)$")


@dataclass(frozen=True, order=True)
class Segment:
    run: str          # the run's start, e.g. 20261218T103612.345Z
    index: int        # 1, 2, ... within the run
    kind: str         # recording | workspace
    path: str


def run_name(time_ns: int) -> str:
    """A run's name from its start time: UTC, basic ISO 8601, milliseconds (sorts in time order)."""
    seconds, ns = divmod(time_ns, 1_000_000_000)
    return time.strftime("%Y%m%dT%H%M%S", time.gmtime(seconds)) + f".{ns // 1_000_000:03d}Z"


def segment_name(kind: str, run: str, index: int) -> str:
    return f"{kind}-{run}-{index:04d}{KINDS[kind]}"


def parse_segment(path: str) -> Segment | None:
    m = SEGMENT_RE.match(os.path.basename(path))
    if m is None or KINDS[m["kind"]] != "." + m["ext"]:
        return None
    return Segment(m["run"], int(m["index"]), m["kind"], path)


def segments(folder: str, kind: str | None = None) -> list[Segment]:
    """Every segment file in ``folder`` (links excluded), oldest first."""
    try:
        names = os.listdir(folder)
    except FileNotFoundError:
        return []
    out = []
    for name in names:
        seg = parse_segment(os.path.join(folder, name))
        if seg is not None and (kind is None or seg.kind == kind) and not os.path.islink(seg.path):
            out.append(seg)
    return sorted(out)


def new_run(folder: str, time_ns: int | None = None) -> str:
    """A run name not used in ``folder`` yet (two starts within one millisecond get the next one)."""
    t_ns = time.time_ns() if time_ns is None else time_ns
    used = {s.run for s in segments(folder)}
    while (run := run_name(t_ns)) in used:
        t_ns += 1_000_000
    return run


def create_exclusive(path: str):
    """Open a new file for writing; never an existing one (FileExistsError)."""
    return open(path, "xb")


def point_link(folder: str, link: str, target: str) -> bool:
    """Make ``folder/link`` a relative symbolic link to ``target`` (atomically). A regular file of
    that name (a recording from before segments) is evidence: it is left alone (False)."""
    path = os.path.join(folder, link)
    if os.path.lexists(path) and not os.path.islink(path):
        return False
    tmp = os.path.join(folder, f".{link}.{os.getpid()}.tmp")
    if os.path.lexists(tmp):
        os.unlink(tmp)
    os.symlink(os.path.basename(target), tmp)
    os.replace(tmp, path)
    return True


def run_of(folder: str, run: str, kind: str = "recording") -> list[str]:
    return [s.path for s in segments(folder, kind) if s.run == run]


def run_segments_since(folder: str, time_ns: int) -> list[str]:
    """The MCAP segments of every run in ``folder`` that started at or after ``time_ns``
    (what one ``cellguard up`` recorded into a folder that may hold earlier runs)."""
    since = run_name(time_ns - time_ns % 1_000_000)
    return [s.path for s in segments(folder, "recording") if s.run >= since]


def recording_paths(paths) -> list[str]:
    """The MCAP files the given paths stand for (module docstring), in time order.
    FileNotFoundError names a path that is not there or a folder with no recording."""
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    out: list[str] = []
    for p in map(os.fspath, paths):
        if os.path.isdir(p):
            segs = segments(p, "recording")
            if segs:
                out += run_of(p, segs[-1].run)
            elif os.path.isfile(os.path.join(p, RECORDING_LINK)):
                out.append(os.path.join(p, RECORDING_LINK))     # a recording from before segments
            else:
                raise FileNotFoundError(f"{p}: no recording in this folder")
        elif os.path.islink(p) and os.path.basename(p) == RECORDING_LINK:
            target = os.path.join(os.path.dirname(p), os.readlink(p))
            seg = parse_segment(target)
            if seg is None or not os.path.exists(target):
                raise FileNotFoundError(f"{p}: links to {os.readlink(p)!r}, which is not a segment here")
            out += run_of(os.path.dirname(p) or ".", seg.run)
        elif os.path.isfile(p):
            out.append(p)
        else:
            raise FileNotFoundError(f"{p}: no such file or folder")
    return out


def prune(folder: str, *, keep_days: float = 0.0, keep_bytes: int = 0, keep_paths=(),
          now_s: float | None = None) -> list[str]:
    """Delete segments older than ``keep_days`` (by their last write) and then, oldest first,
    until all segments together take at most ``keep_bytes``; 0 turns either off. Files in
    ``keep_paths`` (those open now) are never deleted. Returns the paths deleted."""
    now_s = time.time() if now_s is None else now_s
    keep = {os.path.abspath(p) for p in keep_paths}
    sized = []
    for seg in segments(folder):
        try:
            st = os.stat(seg.path)
        except FileNotFoundError:
            continue
        sized.append((seg, st.st_size, st.st_mtime))
    deleted = []
    total = sum(size for _, size, _ in sized)
    for seg, size, mtime in sized:            # oldest first
        if os.path.abspath(seg.path) in keep:
            continue
        too_old = keep_days > 0 and now_s - mtime > keep_days * 86400.0
        too_big = keep_bytes > 0 and total > keep_bytes
        if not (too_old or too_big):
            continue
        try:
            os.unlink(seg.path)
        except FileNotFoundError:
            pass
        total -= size
        deleted.append(seg.path)
    return deleted
