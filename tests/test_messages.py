"""Message helpers: stamping, decoding errors, speed command CRC (black channel)."""

import pytest

from cellguard.runtime.bus import Received
from cellguard.runtime.messages import MessageError, Stamper, check_speed_command, decode, seal_speed_command
from cellguard.runtime.streams import PUBLISHERS, STREAM_TYPES, encoding_for, key, message_type, split_key
from cellguard.v1 import messages_pb2 as pb
from cellguard_abb_gateway.main import CommandGate


def cmd(override=50.0, source="governor"):
    c = pb.SpeedCommand(override_percent=override, mode=pb.SpeedCommand.RUN, distance_m=0.1)
    Stamper(source).stamp(c)
    return seal_speed_command(c)


def test_stamper_sequence_starts_at_one():
    st = Stamper("x")
    a, b = st.stamp(pb.Health()), st.stamp(pb.Health())
    assert (a.header.seq, b.header.seq) == (1, 2) and a.header.source_id == "x" and a.header.stamp_ns > 0


def test_decode_rejects_garbage_and_headerless():
    with pytest.raises(MessageError, match="src"):
        decode("separation", b"\xff\xff\xff\xff", source="src")
    with pytest.raises(MessageError, match="header"):
        decode("separation", pb.Separation(distance_m=1.0).SerializeToString(), source="src")


def test_crc_detects_corruption():
    c = cmd()
    check_speed_command(c, source="t")
    c.override_percent = 100.0
    with pytest.raises(MessageError, match="CRC"):
        check_speed_command(c, source="t")


def rx(msg, encoding=None):
    return Received(msg.SerializeToString(), 0, "k", encoding or encoding_for(type(msg)))


def test_gate_refuses_masquerade_repeat_wrong_type_and_out_of_range():
    gate = CommandGate("governor")
    good = cmd()
    assert gate.accept(rx(good)).override_percent == 50.0
    with pytest.raises(MessageError, match="repeats"):
        gate.accept(rx(good))
    with pytest.raises(MessageError, match="only 'governor'"):
        gate.accept(rx(cmd(source="rogue")))
    with pytest.raises(MessageError, match="unexpected message type"):
        gate.accept(rx(cmd(), encoding="application/protobuf;cellguard.v1.Health"))
    bad = pb.SpeedCommand(override_percent=150.0)
    Stamper("governor").stamp(bad)
    bad.header.seq = 99
    seal_speed_command(bad)
    with pytest.raises(MessageError, match="outside"):
        gate.accept(rx(bad))


def test_stream_graph_one_type_per_key_and_publishers_declared():
    for stream in PUBLISHERS:
        assert stream in STREAM_TYPES
    assert message_type("health/mocap") is pb.Health
    assert key("cell1", "irb120", "joints/raw") == "cellguard/@v1/cell1/irb120/joints/raw"
    assert split_key("cellguard/@v1/c/r/health/x") == ("c", "r", "health/x")
    assert encoding_for(pb.Separation) == "application/protobuf;cellguard.v1.Separation"
    with pytest.raises(KeyError, match="valid streams"):
        message_type("nope")


def test_every_subscribed_stream_has_exactly_one_publishing_service():
    import re
    from pathlib import Path

    services = Path(__file__).resolve().parents[1] / "services"
    published: dict[str, set] = {}
    subscribed: dict[str, set] = {}
    for pkg in services.glob("cellguard_*"):
        text = "\n".join(p.read_text() for p in pkg.glob("*.py"))
        for s in re.findall(r'rt\.publisher\("([^"]+)"', text):
            published.setdefault(s, set()).add(pkg.name)
        for s in re.findall(r'subscribe\(rt\.session, rt\.key\("([^"]+)"\)', text):
            subscribed.setdefault(s, set()).add(pkg.name)
    assert subscribed, "found no subscriptions: the pattern no longer matches the services"
    for stream, subscribers in subscribed.items():
        assert len(published.get(stream, ())) == 1, f"{stream} (subscribed by {subscribers}) has publishers {published.get(stream)}"
        assert stream in PUBLISHERS
        assert published[stream] == {"cellguard_" + PUBLISHERS[stream].replace("-", "_")}


def test_gate_takes_a_restarted_governor_after_its_old_commands_went_stale():
    import time

    gate = CommandGate("governor", restart_quiet_s=0.05)
    first = Stamper("governor")
    for _ in range(5):
        gate.accept(rx(seal_speed_command(first.stamp(pb.SpeedCommand(override_percent=50.0)))))
    restarted = Stamper("governor")          # a new process: seq starts at 1 again
    with pytest.raises(MessageError, match="repeats or goes back"):
        gate.accept(rx(seal_speed_command(restarted.stamp(pb.SpeedCommand(override_percent=50.0)))))
    time.sleep(0.08)                         # silence longer than the stale limit: robot already stopped
    c = gate.accept(rx(seal_speed_command(restarted.stamp(pb.SpeedCommand(override_percent=50.0)))))
    assert c.header.seq == 2 and gate.restarts == 1
    with pytest.raises(MessageError, match="repeats"):
        gate.accept(rx(c))                   # a repeat is still refused
