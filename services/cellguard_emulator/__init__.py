"""IRB-120 controller emulator: plays the RAPID background task's side of the wire protocol.

Behaviour, inputs, outputs, configuration and failure behaviour are documented in
:mod:`cellguard_emulator.server`; the wire format is :mod:`cellguard.runtime.wire` / proto/WIRE.md.

In-process use::

    from cellguard_emulator import Emulator, EmulatorConfig
    with Emulator(EmulatorConfig(port=0)) as emu:
        port = emu.port
        ...
        emu.snapshot()

As a process: ``cellguard-controller-emulator --port 0`` prints ``LISTENING <port>``.
"""

from cellguard_emulator.dynamics import RobotDynamics
from cellguard_emulator.faults import FaultKind, FaultSpec
from cellguard_emulator.irb120 import IRB120
from cellguard_emulator.server import (
    Emulator,
    EmulatorConfig,
    EmulatorSnapshot,
    EmulatorState,
    StopReason,
    Transition,
)
from cellguard_emulator.trajectory import PickPlaceTrajectory

__all__ = [
    "Emulator",
    "EmulatorConfig",
    "EmulatorSnapshot",
    "EmulatorState",
    "FaultKind",
    "FaultSpec",
    "IRB120",
    "PickPlaceTrajectory",
    "RobotDynamics",
    "StopReason",
    "Transition",
]
