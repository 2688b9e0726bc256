"""The gateway's black-channel checks on governor commands: delay and loss (besides corruption,
masquerade and repetition, tested in test_messages.py)."""

import pytest

from cellguard.runtime.bus import Received
from cellguard.runtime.messages import MessageError, Stamper, now_ns, seal_speed_command
from cellguard.runtime.streams import encoding_for
from cellguard.v1 import messages_pb2 as pb
from cellguard_abb_gateway.main import CommandGate

MS = 1_000_000


def commands(n, stamper=None):
    st = stamper or Stamper("governor")
    out = []
    for _ in range(n):
        c = pb.SpeedCommand(override_percent=50.0, mode=pb.SpeedCommand.RUN, distance_m=0.1)
        st.stamp(c)
        out.append(seal_speed_command(c))
    return out


def rx(c):
    return Received(c.SerializeToString(), 0, "k", encoding_for(pb.SpeedCommand))


def test_delayed_command_refused():
    gate = CommandGate("governor", max_delay_s=0.05)
    c, c2 = commands(2)
    with pytest.raises(MessageError, match="delayed"):
        gate.accept(rx(c), now=c.header.stamp_ns + 80 * MS)
    with pytest.raises(MessageError, match="future"):
        gate.accept(rx(c2), now=c2.header.stamp_ns - 80 * MS)


def test_loss_detected_once_but_local_ring_drops_are_not_loss():
    gate = CommandGate("governor")
    cs = commands(10)
    now = now_ns()
    gate.accept(rx(cs[0]), now=now, dropped_total=0)
    gate.accept(rx(cs[1]), now=now, dropped_total=0)
    # the ring overwrote cs[2] itself: not a loss
    gate.accept(rx(cs[3]), now=now, dropped_total=1)
    # cs[4] and cs[5] never arrived: a loss, reported once
    with pytest.raises(MessageError, match="2 command\\(s\\) lost"):
        gate.accept(rx(cs[6]), now=now, dropped_total=1)
    gate.accept(rx(cs[7]), now=now, dropped_total=1)
    # a drop counted before its successor is taken does not raise a false loss later
    gate.accept(rx(cs[8]), now=now, dropped_total=2)
    gate.accept(rx(cs[9]), now=now, dropped_total=2)


def test_the_clock_tolerance_is_a_setting_of_todays_value():
    """``command_clock_tolerance_s`` (default 20 ms, the gate's own default) refuses a command
    stamped further ahead; the gateway passes it to its gate."""
    import inspect

    from cellguard.runtime.config import ConfigError
    from cellguard_abb_gateway.main import GatewaySettings

    default = inspect.signature(CommandGate).parameters["clock_tolerance_s"].default
    assert GatewaySettings().command_clock_tolerance_s == default == 0.02
    with pytest.raises(ConfigError, match="command_clock_tolerance_s"):
        GatewaySettings(command_clock_tolerance_s=0.0)
    c = commands(1)[0]
    gate = CommandGate("governor", clock_tolerance_s=0.1)
    gate.accept(rx(c), now=c.header.stamp_ns - 80 * MS)      # 80 ms ahead: within 100 ms
    gate = CommandGate("governor", clock_tolerance_s=GatewaySettings().command_clock_tolerance_s)
    with pytest.raises(MessageError, match="future"):
        gate.accept(rx(c), now=c.header.stamp_ns - 80 * MS)
