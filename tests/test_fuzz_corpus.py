"""The fuzz corpus as regression cases, and a short live gateway campaign.

``tests/fuzz_corpus/<target>/`` holds the seeds, the inputs the coverage-guided benchmark
(``make bench ARGS=fuzz``, bench/bench_fuzz.py) kept for new coverage, and any finding
(``finding-*``). Each is replayed through its target's check (bench/fuzz_targets.py): no
exception, every safety property holds, and the outcome is named. The campaign against a live
gateway process is the benchmark's, with 3,000 frames instead of 100,000.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from bench.fuzz_targets import CHECKS, TARGETS, seed_inputs

CORPUS = Path(__file__).resolve().parent / "fuzz_corpus"
CASES = sorted((t, p) for t in TARGETS for p in (CORPUS / t).iterdir() if p.is_file())


def test_every_target_has_a_corpus():
    for target in TARGETS:
        assert any(t == target for t, _ in CASES), f"no corpus for {target} in {CORPUS}"


@pytest.mark.parametrize("target,path", CASES, ids=[f"{t}/{p.name}" for t, p in CASES])
def test_corpus_input_is_answered_safely(target: str, path: Path):
    outcome = CHECKS[target](path.read_bytes())
    assert outcome.startswith(("valid", "refused")), outcome


def test_seeds_are_valid_inputs():
    """The seeds are what the cell sends when all is well: each is taken, none refused. (The
    gate's first seed keeps the stamp it was made with: the committed one is refused as
    delayed, a replay.)"""
    for target, seeds in seed_inputs().items():
        for i, data in enumerate(seeds):
            if target == "gate" and i == 0:
                continue
            outcome = CHECKS[target](data)
            assert outcome.startswith("valid"), (target, i, outcome)
    assert CHECKS["gate"]((CORPUS / "gate" / "seed-00").read_bytes()) == "refused:gate-delayed"


def test_corrupted_inputs_are_refused():
    """A bit flipped in a sealed command, a NaN in a joint frame, a wrong length: refused."""
    import struct

    from cellguard.runtime import wire

    gate_seed = seed_inputs()["gate"][1]
    body = bytearray(gate_seed)
    body[0] = 0b0110                    # keep the stamp fresh and the source, do not re-seal
    body[-3] ^= 0x40
    assert CHECKS["gate"](bytes(body)).startswith("refused:gate-")
    frame = bytearray(wire.encode(wire.JointPositionFrame.from_joints(5, [0.1] * 6)))
    struct.pack_into("<f", frame, 24, float("nan"))
    assert CHECKS["wire"](bytes([0, 0]) + bytes(frame)) == "refused:gateway:bad_value"
    struct.pack_into("<i", frame, 0, 300)
    assert CHECKS["wire"](bytes([0, 0]) + bytes(frame)) == "refused:gateway:bad_length"


@pytest.mark.slow
def test_live_gateway_counts_and_answers_every_bad_input(tmp_path):
    """A real gateway process: every bad controller frame counted by kind, exactly; every valid
    joint frame published and no other; every corrupted command refused with a stop frame."""
    from bench.fuzz_gateway import run_campaign

    report = run_campaign(frames=3000, commands=600, seed=7, frames_per_connection=400, workdir=tmp_path,
                          log=lambda *_: None)
    assert report["failures"] == [], report
    assert report["crashes"] == 0
    assert sum(report["expected_errors"].values()) > 1000
    assert report["refused_commands"] == report["commands"]["corrupted"] > 0


def test_a_flip_that_decodes_to_the_same_command_is_the_same_command():
    """Found by the live campaign: 1 single-byte flip in ~2,000 of a sealed command passed the
    gate. Each was in the crc32 field's last varint byte, in bits above 2^32 that protobuf drops
    when it reads a uint32: the command decoded is the very one the governor sealed. The CRC
    guards the command, not its encoding; this case stays taken, and any flip that changes
    the command is refused."""
    from cellguard.runtime.messages import Stamper, check_speed_command, decode, seal_speed_command
    from cellguard.v1 import messages_pb2 as pb

    stamper, stamp_ns = Stamper("governor"), 1_797_000_000_000_000_000
    while True:                 # a command whose crc32 takes a 5-byte varint (15 in 16 do)
        cmd = pb.SpeedCommand(override_percent=42.0, mode=pb.SpeedCommand.RUN, distance_m=1.0, state="RUN")
        stamper.stamp(cmd, stamp_ns)
        seal_speed_command(cmd)
        if cmd.crc32 >= 1 << 28:
            break
        stamp_ns += 1
    data = cmd.SerializeToString()
    changed = 0
    for pos in range(len(data)):
        for bit in range(8):
            flipped = bytearray(data)
            flipped[pos] ^= 1 << bit
            try:
                got = decode("speed_cmd", bytes(flipped), source="test")
                check_speed_command(got, source="test")
            except ValueError:
                continue            # refused (MessageError is a ValueError)
            if got != cmd:
                changed += 1
            else:
                assert pos == len(data) - 1 and bit >= 4, (pos, bit)   # only the dropped bits
    assert changed == 0, f"{changed} flips changed the command and passed its CRC"
