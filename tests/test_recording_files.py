"""Recordings on disk: segment names, what a path given to a reader stands for, retention, and
the recorder's segment writer (split by duration and size, flushed so a kill loses little).
Files are checked with the Python MCAP reader here and with the official MCAP CLI where it is
installed (tests/mcap_cli.py)."""

import os
import random
import shutil

import pytest

from cellguard.telemetry.recording_files import (RECORDING_LINK, create_exclusive, new_run, parse_segment, point_link, prune,
                                       recording_paths, run_name, run_segments_since, segment_name, segments)
from mcap_cli import mcap_doctor, mcap_recover, require_mcap_cli


def touch(path, size=0, mtime=None):
    with open(path, "wb") as fh:
        fh.write(b"x" * size)
    if mtime is not None:
        os.utime(path, (mtime, mtime))
    return str(path)


def test_run_names_sort_in_time_order_and_never_repeat(tmp_path):
    a = run_name(1_766_053_000_123_000_000)
    b = run_name(1_766_053_000_124_000_000)
    c = run_name(1_766_139_400_000_000_000)
    assert a == "20251218T101640.123Z" and sorted([c, b, a]) == [a, b, c]
    touch(tmp_path / segment_name("recording", a, 1))
    assert new_run(str(tmp_path), 1_766_053_000_123_400_000) == b    # same millisecond: the next one
    seg = parse_segment(segment_name("workspace", a, 12))
    assert (seg.run, seg.index, seg.kind) == (a, 12, "workspace")
    assert parse_segment("recording-20251218T101640.123Z-0001.rrd") is None
    assert parse_segment("recording.mcap") is None


def test_a_file_is_never_opened_twice(tmp_path):
    path = touch(tmp_path / "recording-20251218T101640.123Z-0001.mcap", 10)
    with pytest.raises(FileExistsError):
        create_exclusive(path)
    assert os.path.getsize(path) == 10


def test_what_a_path_stands_for(tmp_path):
    old, new = "20251218T101640.123Z", "20251218T111640.000Z"
    o1 = touch(tmp_path / segment_name("recording", old, 1))
    n1 = touch(tmp_path / segment_name("recording", new, 1))
    n2 = touch(tmp_path / segment_name("recording", new, 2))
    touch(tmp_path / segment_name("workspace", new, 1))
    assert point_link(str(tmp_path), RECORDING_LINK, o1)
    assert recording_paths(str(tmp_path / RECORDING_LINK)) == [o1]          # the run it points into
    assert point_link(str(tmp_path), RECORDING_LINK, n2)
    assert os.readlink(tmp_path / RECORDING_LINK) == os.path.basename(n2)   # relative: the folder moves whole
    assert recording_paths(str(tmp_path / RECORDING_LINK)) == [n1, n2]
    assert recording_paths(str(tmp_path)) == [n1, n2]                       # a folder: its newest run
    assert recording_paths(n1) == [n1]                                      # one segment: itself
    assert recording_paths([o1, n2]) == [o1, n2]
    assert run_segments_since(str(tmp_path), 1_766_056_600_000_000_000) == [n1, n2]
    with pytest.raises(FileNotFoundError, match="no such file"):
        recording_paths(str(tmp_path / "nothing.mcap"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no recording"):
        recording_paths(str(tmp_path / "empty"))


def test_a_recording_from_before_segments_is_left_alone(tmp_path):
    legacy = touch(tmp_path / RECORDING_LINK, 7)
    seg = touch(tmp_path / segment_name("recording", "20251218T101640.123Z", 1))
    assert not point_link(str(tmp_path), RECORDING_LINK, seg)
    assert not os.path.islink(legacy) and os.path.getsize(legacy) == 7
    assert recording_paths(legacy) == [legacy]


def test_retention_by_age_and_by_size_oldest_first_never_the_open_file(tmp_path):
    now = 1_766_053_000.0
    runs = [run_name(int((now - 86400 * d) * 1e9)) for d in (10, 5, 1, 0)]
    paths = [touch(tmp_path / segment_name("recording", r, 1), 1000, now - 86400 * d)
             for r, d in zip(runs, (10, 5, 1, 0))]
    rrd = touch(tmp_path / segment_name("workspace", runs[0], 1), 500, now - 86400 * 10)
    other = touch(tmp_path / "notes.txt", 5000, now - 86400 * 30)
    assert prune(str(tmp_path), now_s=now) == []                                 # both off: keep all
    assert prune(str(tmp_path), keep_days=7, now_s=now, keep_paths=[rrd]) == [paths[0]]
    assert os.path.exists(rrd) and os.path.exists(other)
    deleted = prune(str(tmp_path), keep_bytes=2100, now_s=now, keep_paths=[paths[1]])
    assert deleted == [rrd, paths[2]]                 # 500 + 3000 > 2100: oldest first, the kept one skipped
    assert [s.path for s in segments(str(tmp_path))] == [paths[1], paths[3]]
    assert os.path.exists(other)                      # not a segment: never touched


# ---- the recorder's segment writer ----

class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def _write(files, n, *, start=0, size=500):
    from cellguard.runtime.messages import Stamper
    from cellguard.v1 import messages_pb2 as pb

    st = Stamper("test")
    rng = random.Random(start)
    for i in range(start, start + n):
        msg = st.stamp(pb.HumanPose(person_id=rng.randbytes(size // 2).hex()))   # hardly compressible
        msg.header.seq = i + 1
        files.write("cellguard/@v1/cell1/irb120/human", msg.SerializeToString(),
                    log_time_ns=1_000_000_000 + i * 1_000_000, publish_time_ns=msg.header.stamp_ns)


def _seqs(path):
    from cellguard.tools.report import iter_recording

    return [m.header.seq for _s, _t, m, _l in iter_recording(path)]


def _split_run(folder):
    from cellguard_recorder.segments import SegmentedRecording

    clock = Clock()
    files = SegmentedRecording(str(folder), split_s=10.0, split_bytes=100_000, clock=clock)
    files.metadata("config/governor", {"service": "governor", "json": "{}"})
    _write(files, 100)
    clock.t = 10.0
    assert files.tick()                               # 10 s: a new segment
    _write(files, 100, start=100)
    clock.t = 11.0
    assert not files.tick()
    for k in range(20):                               # ~250 kB on disk: at least one split by size
        _write(files, 50, start=200 + 50 * k)
        clock.t += 0.3                                # a flush every other batch puts it on disk
        files.tick()
    files.close()
    return files


def _killed_copy(folder):
    """What is on disk when the process dies mid-segment (a copy taken before close is exactly
    that): 300 messages before the last flush, 50 after it."""
    from cellguard_recorder.segments import SegmentedRecording

    clock = Clock()
    files = SegmentedRecording(str(folder / "rec"), flush_period_s=0.5, clock=clock)
    _write(files, 300)
    clock.t = 0.6
    files.tick()                                      # flush due
    _write(files, 50, start=300)                      # after the flush: may be lost
    shutil.copy(files.path, folder / "killed.mcap")
    files.close()
    return str(folder / "killed.mcap")


def test_segments_split_by_duration_and_size_each_a_whole_recording(tmp_path):
    from cellguard.tools.report import recording_summary

    files = _split_run(tmp_path)
    paths = recording_paths(str(tmp_path))
    assert paths == files.paths and len(paths) >= 3
    assert os.readlink(tmp_path / RECORDING_LINK) == os.path.basename(paths[-1])
    assert _seqs(paths[0]) == list(range(1, 101))
    assert _seqs(str(tmp_path)) == list(range(1, 1201))          # the run, in order, nothing lost
    for p in paths:
        one = recording_summary(p)
        assert "config/governor" in one["metadata"]              # configurations again in each segment
        assert one["metadata"]["recorder"] == {t: str(n) for t, n in one["counts"].items()}
    for p in paths[1:-1]:
        assert os.path.getsize(p) < 100_000 + (1 << 20)           # within one chunk past the limit


def test_segments_pass_mcap_doctor(tmp_path):
    require_mcap_cli()
    for p in _split_run(tmp_path).paths:
        mcap_doctor(p)


def test_a_killed_writer_leaves_what_it_flushed(tmp_path):
    assert _seqs(_killed_copy(tmp_path)) == list(range(1, 301))  # read up to the last whole record


def test_a_killed_writers_file_is_recovered_by_mcap_recover(tmp_path):
    require_mcap_cli()
    killed = _killed_copy(tmp_path)
    recovered = str(tmp_path / "recovered.mcap")
    mcap_recover(killed, recovered)
    mcap_doctor(recovered)
    assert _seqs(recovered) == list(range(1, 301))
