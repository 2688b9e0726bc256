"""Static check of the RAPID sources in rapid/ (no controller, no RobotStudio needed).

1. Syntax, with a small checker written for the subset of RAPID we use: balanced
   MODULE/PROC/FUNC/TRAP/RECORD/IF/WHILE/FOR/TEST blocks, ELSE/ELSEIF/CASE in the right block,
   at most one ERROR handler per routine, every statement ends with ';', every identifier is
   declared in the file or is a RAPID built-in from the list below (identifiers are
   case-insensitive; optional-argument names after '\\' and record fields after '.' are not
   checked). This is not the RAPID compiler: load the modules in RobotStudio to be sure
   (rapid/README.md).
2. Every protocol constant in the RAPID code equals cellguard.runtime.wire's definition, and the
   PackRawBytes/UnpackRawBytes calls have exactly wire's field order, offsets and types.
3. The byte vectors (proto/wire_vectors.json) decode per the RAPID offsets to their fields.
4. Degrees become radians in one routine only; one SocketSend per JOINT_POSITION frame.
5. The RAPID code is what the emulator models (cellguard_emulator.rapid_task): the same
   constants, the same clocks read and restarted in the same routines, the same resume gate
   and acknowledgement, so the emulator tests of timing and resume speak for these modules.
"""

from __future__ import annotations

import json
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from cellguard.runtime import wire
from cellguard_emulator import EmulatorConfig
from cellguard_emulator import rapid_task

ROOT = Path(__file__).resolve().parents[1]
RAPID_DIR = ROOT / "rapid"
SERVER = RAPID_DIR / "CgSpeedServer.mod"
MOTION = RAPID_DIR / "CgSpeedMotion.sys"
HALT_RW6 = RAPID_DIR / "CgSpeedHalt_RW6.sys"
HALT_RW7 = RAPID_DIR / "CgSpeedHalt_RW7.sys"
# Routines the speed server calls from the halt module loaded beside it (one per RobotWare).
EXTERNAL_ROUTINES = frozenset({"cghaltmotion"})
VECTORS = json.loads((ROOT / "proto" / "wire_vectors.json").read_text())

# RAPID built-ins used by our modules (RAPID Instructions, Functions and Data types manual;
# Socket Messaging is RobotWare option 616-1 PC Interface). Lower case.
RAPID_BUILTINS = frozenset(
    """
    num dnum bool string byte socketdev rawbytes clock intnum jointtarget robjoint extjoint
    true false pi errno wait_max dint udint float4 socket_closed socket_created socket_bound
    err_sock_closed err_sock_timeout
    socketcreate socketbind socketlisten socketaccept socketsend socketreceive socketclose
    socketgetstatus socketpeek packrawbytes unpackrawbytes clearrawbytes rawbyteslen
    cjointt stopmove startmove speedrefresh ipers itimer idelete connect with
    tpwrite errwrite clkreset clkstart clkread waittime exitcycle skipwarn raise return
    getsysinfo valtostr
    """.split()
)
RAPID_KEYWORDS = frozenset(
    """
    module endmodule proc endproc func endfunc trap endtrap record endrecord if then else
    elseif endif while do endwhile for from to step endfor test case default endtest error
    undo backward and or not xor div mod local task var pers const inout
    """.split()
)
SWITCH_OR_OPTIONAL_ARG = re.compile(r"\\\s*[A-Za-z_]\w*")  # \Time:=, \Quick, \IntX:=
IDENT = re.compile(r"[A-Za-z_]\w*")
STRING = re.compile(r'"(?:[^"\\]|\\.|"")*"')
DECL = re.compile(
    r"^(?:(?:LOCAL|TASK)\s+)?(VAR|PERS|CONST)\s+(\w+)\s+(\w+)\s*(\{[^}]*\})?\s*(?::=\s*(.*))?;$", re.I
)


# ----------------------------------------------------------------- the checker


@dataclass
class Statement:
    line: int
    text: str
    routine: str | None


@dataclass
class RapidFile:
    path: Path
    module: str = ""
    statements: list[Statement] = field(default_factory=list)
    declarations: dict[str, tuple[str, str, str | None]] = field(default_factory=dict)
    """lower-case name -> (storage, type, initial value text)."""
    routines: dict[str, int] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)

    def const(self, name: str) -> str:
        storage, _, value = self.declarations[name.lower()]
        assert value is not None, f"{name} has no value"
        return value


def _strip_comment(line: str) -> str:
    out, in_string, i = [], False, 0
    while i < len(line):
        c = line[i]
        if c == '"':
            in_string = not in_string
        elif c == "!" and not in_string:
            break
        out.append(c)
        i += 1
    return "".join(out).strip()


_HEADER_PATTERNS = [
    ("MODULE", re.compile(r"^MODULE\s+(\w+)(\s*\([^)]*\))?$", re.I)),
    ("PROC", re.compile(r"^(?:LOCAL\s+)?PROC\s+(\w+)\s*\((.*)\)$", re.I)),
    ("FUNC", re.compile(r"^(?:LOCAL\s+)?FUNC\s+\w+\s+(\w+)\s*\((.*)\)$", re.I)),
    ("TRAP", re.compile(r"^(?:LOCAL\s+)?TRAP\s+(\w+)$", re.I)),
    ("RECORD", re.compile(r"^RECORD\s+(\w+)$", re.I)),
    ("IF", re.compile(r"^IF\b.*\bTHEN$", re.I)),
    ("WHILE", re.compile(r"^WHILE\b.*\bDO$", re.I)),
    ("FOR", re.compile(r"^FOR\s+(\w+)\s+FROM\b.*\bDO$", re.I)),
    ("TEST", re.compile(r"^TEST\b.*$", re.I)),
]
_MIDDLE_PATTERNS = [
    ("IF", re.compile(r"^ELSEIF\b.*\bTHEN$", re.I)),
    ("IF", re.compile(r"^ELSE$", re.I)),
    ("TEST", re.compile(r"^CASE\b.*:$", re.I)),
    ("TEST", re.compile(r"^DEFAULT\s*:$", re.I)),
]
_END = re.compile(r"^END(MODULE|PROC|FUNC|TRAP|RECORD|IF|WHILE|FOR|TEST)$", re.I)
_HANDLER = re.compile(r"^(ERROR(\s*\([^)]*\))?|UNDO|BACKWARD)$", re.I)
_CONTINUES = re.compile(r"(,|\(|\+|-|\*|/|:=|\bAND|\bOR|\bXOR|\bNOT)$", re.I)


def parse_rapid(path: Path) -> RapidFile:
    rf = RapidFile(path)
    stack: list[tuple[str, int]] = []
    routine: str | None = None
    handlers: set[str] = set()
    routine_locals: set[str] = set()
    pending = ""
    pending_line = 0
    lines = path.read_text().splitlines()
    for lineno, raw in enumerate(lines, start=1):
        text = _strip_comment(raw)
        if not text:
            continue
        if pending:
            text = pending + " " + text
            lineno_stmt = pending_line
        else:
            lineno_stmt = lineno
        where = f"{path.name}:{lineno_stmt}"
        kind = next((k for k, pat in _HEADER_PATTERNS if pat.match(text)), None)
        if kind is not None and not (kind == "TEST" and text.endswith(";")):
            pending = ""
            m = next(pat for k, pat in _HEADER_PATTERNS if k == kind).match(text)
            if kind == "MODULE":
                if stack:
                    rf.errors.append(f"{where}: MODULE inside {stack[-1][0]}")
                rf.module = m.group(1)
            elif kind in ("PROC", "FUNC", "TRAP"):
                if [k for k, _ in stack] != ["MODULE"]:
                    rf.errors.append(f"{where}: {kind} not directly inside MODULE")
                routine = m.group(1)
                rf.routines[routine.lower()] = lineno_stmt
                handlers = set()
                routine_locals = set()
                if kind in ("PROC", "FUNC"):
                    for param in filter(None, (p.strip() for p in m.group(2).split(","))):
                        words = param.replace("\\", " ").split()
                        routine_locals.add(words[-1].lower())
            elif kind == "FOR":
                routine_locals.add(m.group(1).lower())
            stack.append((kind, lineno_stmt))
            rf.statements.append(Statement(lineno_stmt, text, routine))
            continue
        mid = next((k for k, pat in _MIDDLE_PATTERNS if pat.match(text)), None)
        if mid is not None:
            pending = ""
            if not stack or stack[-1][0] != mid:
                rf.errors.append(f"{where}: {text.split()[0]} outside {mid}")
            rf.statements.append(Statement(lineno_stmt, text, routine))
            continue
        m = _END.match(text)
        if m:
            pending = ""
            want = m.group(1).upper()
            if not stack or stack[-1][0] != want:
                got = stack[-1] if stack else ("nothing", 0)
                rf.errors.append(f"{where}: END{want} closes {got[0]} opened at line {got[1]}")
            else:
                stack.pop()
                if want in ("PROC", "FUNC", "TRAP"):
                    _ROUTINE_LOCALS[(path, routine.lower())] = routine_locals
                    routine = None
            continue
        if _HANDLER.match(text):
            pending = ""
            word = text.split("(")[0].strip().upper()
            if routine is None:
                rf.errors.append(f"{where}: {word} outside a routine")
            elif word in handlers:
                rf.errors.append(f"{where}: second {word} handler in {routine}")
            elif len(stack) != 2:
                rf.errors.append(f"{where}: {word} inside an open {stack[-1][0]} block")
            handlers.add(word)
            continue
        if text.endswith(";"):
            pending = ""
            d = DECL.match(text)
            if d:
                storage, type_, name, _dims, value = d.groups()
                if routine is None:
                    rf.declarations[name.lower()] = (storage.upper(), type_.lower(), value)
                else:
                    routine_locals.add(name.lower())
                if type_.lower() not in RAPID_BUILTINS:
                    rf.errors.append(f"{where}: unknown data type {type_!r}")
            rf.statements.append(Statement(lineno_stmt, text, routine))
            continue
        if _CONTINUES.search(text):
            pending, pending_line = text, lineno_stmt
            continue
        rf.errors.append(f"{where}: statement does not end with ';': {text!r}")
        pending = ""
    if pending:
        rf.errors.append(f"{path.name}:{pending_line}: unterminated statement {pending!r}")
    for kind, line in stack:
        rf.errors.append(f"{path.name}:{line}: {kind} never closed")
    _check_identifiers(rf)
    return rf


_ROUTINE_LOCALS: dict[tuple[Path, str], set[str]] = {}


def _identifiers(text: str) -> list[str]:
    text = STRING.sub('""', text)
    text = SWITCH_OR_OPTIONAL_ARG.sub(" ", text)
    text = re.sub(r"\.\s*[A-Za-z_]\w*", " ", text)  # record fields
    text = re.sub(r"\b\d+(\.\d*)?([eE][+-]?\d+)?\b", " ", text)
    return IDENT.findall(text)


def _check_identifiers(rf: RapidFile) -> None:
    known_global = set(rf.declarations) | set(rf.routines) | RAPID_BUILTINS | RAPID_KEYWORDS | EXTERNAL_ROUTINES
    known_global.add(rf.module.lower())
    for st in rf.statements:
        local = _ROUTINE_LOCALS.get((rf.path, st.routine.lower()), set()) if st.routine else set()
        text = st.text
        if DECL.match(text):
            # check only the initial value and dimensions of a declaration
            d = DECL.match(text)
            text = (d.group(4) or "") + " " + (d.group(5) or "")
        elif re.match(r"^(?:LOCAL\s+)?(PROC|FUNC|TRAP|MODULE)\b", text, re.I):
            continue
        for ident in _identifiers(text):
            low = ident.lower()
            if low not in known_global and low not in local:
                rf.errors.append(f"{rf.path.name}:{st.line}: undeclared identifier {ident!r}")


@dataclass(frozen=True)
class RawCall:
    instruction: str
    line: int
    routine: str | None
    buffer: str
    index: int
    value: str
    kind: str  # "int32" | "float32"


_RAW_KIND = {r"\intx:=dint": "int32", r"\float4": "float32"}


def raw_calls(rf: RapidFile) -> list[RawCall]:
    calls = []
    for st in rf.statements:
        m = re.match(r"^(PackRawBytes|UnpackRawBytes)\s+(.*?)\s*(\\\s*\w+(?:\s*:=\s*\w+)?)\s*;$", st.text, re.I)
        if not m:
            continue
        instr, args, switch = m.group(1), [a.strip() for a in m.group(2).split(",")], m.group(3)
        kind = _RAW_KIND.get(re.sub(r"\s+", "", switch).lower())
        assert kind is not None, f"{rf.path.name}:{st.line}: unsupported packing {switch!r}"
        if instr.lower() == "packrawbytes":
            value, buffer, index = args
        else:
            buffer, index, value = args
        calls.append(RawCall(instr, st.line, st.routine, buffer, int(index), value, kind))
    return calls


# ----------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def server() -> RapidFile:
    return parse_rapid(SERVER)


@pytest.fixture(scope="module")
def motion() -> RapidFile:
    return parse_rapid(MOTION)


# ----------------------------------------------------------------- 1. syntax


def test_rapid_files_exist() -> None:
    assert SERVER.is_file() and MOTION.is_file()
    assert (RAPID_DIR / "README.md").is_file()


@pytest.mark.parametrize("path", [SERVER, MOTION, HALT_RW6, HALT_RW7], ids=lambda p: p.name)
def test_rapid_parses(path: Path) -> None:
    rf = parse_rapid(path)
    assert rf.errors == []
    assert rf.module == (path.stem if path not in (HALT_RW6, HALT_RW7) else "CgSpeedHalt")


def test_checker_catches_mistakes(tmp_path: Path) -> None:
    bad = tmp_path / "Bad.mod"
    bad.write_text(
        "MODULE Bad\n"
        "    VAR num x := 0;\n"
        "    PROC main()\n"
        "        IF x = 0 THEN\n"
        "            x := y + 1;\n"
        "        ENDWHILE\n"
        "        x := 2\n"
        "        FOR i FROM 1 TO 3 DO\n"
        "            x := i;\n"
        "        ENDFOR\n"
        "        x := i;\n"
        "    ERROR\n"
        "        RETURN;\n"
        "    ERROR\n"
        "    ENDPROC\n"
    )
    errors = "\n".join(parse_rapid(bad).errors)
    assert "undeclared identifier 'y'" in errors
    assert "ENDWHILE closes IF" in errors
    assert "does not end with ';'" in errors
    assert "second ERROR handler" in errors
    assert "MODULE never closed" in errors
    # the FOR variable is only known inside its routine; here it is used after ENDFOR,
    # which RAPID rejects but this checker accepts (documented limitation: no block scopes)


def test_motion_module_is_one_call_for_the_user(motion: RapidFile) -> None:
    assert "cgspeedinit" in motion.routines
    text = MOTION.read_text()
    assert re.search(r"CONNECT\s+cg_override_int\s+WITH\s+CgOverrideTrap;", text)
    assert re.search(r"IPers\s+cg_override_pct\s*,\s*cg_override_int;", text)
    assert re.search(r"TRAP\s+CgOverrideTrap", text)
    assert "SpeedRefresh" in text
    assert "(SYSMODULE)" in text.splitlines()[0]


def test_shared_pers_declared_identically_in_both_tasks(server: RapidFile, motion: RapidFile) -> None:
    assert server.declarations["cg_override_pct"] == motion.declarations["cg_override_pct"]
    assert server.declarations["cg_override_pct"][0] == "PERS"


# ----------------------------------------------------------------- 2. constants and layout

RAPID_CONSTANTS = {
    "CG_MSG_JOINT_POSITION": wire.MSG_JOINT_POSITION,
    "CG_MSG_SPEED": wire.MSG_SPEED,
    "CG_COMM_TOPIC": wire.COMM_TOPIC,
    "CG_REPLY_INVALID": wire.REPLY_INVALID,
    "CG_N_JOINT_SLOTS": wire.N_JOINT_SLOTS,
    "CG_N_ROBOT_JOINTS": wire.N_ROBOT_JOINTS,
    "CG_JOINT_POSITION_LENGTH": wire.JOINT_POSITION_LENGTH,
    "CG_SPEED_LENGTH": wire.SPEED_LENGTH,
    "CG_SPEED_FRAME_SIZE": wire.SPEED_FRAME_SIZE,
    "CG_MODE_RUN": wire.MODE_RUN,
    "CG_MODE_STOP": wire.MODE_STOP,
    "CG_OVERRIDE_MIN_PERCENT": wire.OVERRIDE_MIN_PERCENT,
    "CG_OVERRIDE_MAX_PERCENT": wire.OVERRIDE_MAX_PERCENT,
    "CG_VALID_FOR_MIN_MS": wire.VALID_FOR_MIN_MS,
    "CG_VALID_FOR_MAX_MS": wire.VALID_FOR_MAX_MS,
    "CG_INT32_MAX": wire.INT32_MAX,
    "CG_MSG_CONTROLLER_STATUS": wire.MSG_CONTROLLER_STATUS,
    "CG_CONTROLLER_STATUS_LENGTH": wire.CONTROLLER_STATUS_LENGTH,
    "CG_STATUS_EVERY_N_JOINT_FRAMES": wire.STATUS_EVERY_N_JOINT_FRAMES,
    "CG_PROGRAM_UNKNOWN": wire.PROGRAM_UNKNOWN,
    "CG_PROGRAM_RUNNING": wire.PROGRAM_RUNNING,
    "CG_PROGRAM_STOPPED": wire.PROGRAM_STOPPED,
    "CG_TRI_FALSE": wire.TRI_FALSE,
    "CG_TRI_TRUE": wire.TRI_TRUE,
    "CG_SEQ_WINDOW": wire.SEQ_WINDOW,
    "cg_port": wire.DEFAULT_CONTROLLER_PORT,
    "cg_joint_period_s": wire.DEFAULT_JOINT_PERIOD_MS / 1000.0,
}
# Constants that are RAPID-internal (not protocol facts).
RAPID_INTERNAL = {"cg_state_waiting", "cg_state_stopped", "cg_state_running", "cg_retry_s", "cg_watchdog_s"}
# Constants and site settings the emulator's model of these modules uses.
EMULATOR_MODEL_CONSTANTS = {
    "CG_POLL_S": rapid_task.POLL_S,
    "CG_CLOCK_SPAN_S": rapid_task.CLOCK_SPAN_S,
    "CG_BEAT_TIMEOUT_S": rapid_task.BEAT_TIMEOUT_S,
    "cg_reaction_s": rapid_task.DEFAULT_REACTION_S,
    "cg_resume_frames": EmulatorConfig().resume_run_frames,
}


@pytest.mark.parametrize("name,expected", sorted(RAPID_CONSTANTS.items()))
def test_protocol_constant_equals_wire(server: RapidFile, name: str, expected: float) -> None:
    assert float(server.const(name)) == pytest.approx(float(expected), abs=0)


@pytest.mark.parametrize("name,expected", sorted(EMULATOR_MODEL_CONSTANTS.items()))
def test_constant_equals_the_emulator_model(server: RapidFile, name: str, expected: float) -> None:
    assert float(server.const(name)) == pytest.approx(float(expected), abs=0)


def test_every_rapid_constant_is_checked(server: RapidFile) -> None:
    checked = {n.lower() for n in RAPID_CONSTANTS} | {n.lower() for n in EMULATOR_MODEL_CONSTANTS} | RAPID_INTERNAL
    consts = {n for n, (storage, _, _) in server.declarations.items() if storage == "CONST"}
    assert consts - checked == set(), "add new RAPID constants to RAPID_CONSTANTS or RAPID_INTERNAL"


def _field_of_tx(value: str) -> str:
    named = {
        "CG_JOINT_POSITION_LENGTH": "length",
        "CG_MSG_JOINT_POSITION": "msg_type",
        "CG_COMM_TOPIC": "comm_type",
        "CG_REPLY_INVALID": "reply_code",
        "cg_joint_seq": "seq",
    }
    if value in named:
        return named[value]
    m = re.fullmatch(r"cg_q_rad\{(\d+)\}", value)
    assert m, f"unexpected packed value {value!r}"
    return f"positions_rad[{int(m.group(1)) - 1}]"


def _field_of_rx(value: str) -> str:
    assert value.startswith("cg_rx_"), value
    return value[len("cg_rx_"):]


def test_joint_frame_packing_matches_wire_layout(server: RapidFile) -> None:
    calls = [c for c in raw_calls(server) if c.buffer == "cg_tx"]
    got = [(c.index - 1, _field_of_tx(c.value), c.kind) for c in calls]
    want = [(f.offset, f.name, f.kind) for f in wire.JOINT_POSITION_LAYOUT]
    assert got == want  # same fields, offsets, types and order
    assert {c.routine for c in calls} == {"CgSendJoints"}


def test_speed_frame_unpacking_matches_wire_layout(server: RapidFile) -> None:
    calls = [c for c in raw_calls(server) if c.buffer == "cg_rx"]
    got = [(c.index - 1, _field_of_rx(c.value), c.kind) for c in calls]
    want = [(f.offset, f.name, f.kind) for f in wire.SPEED_LAYOUT]
    assert got == want
    assert {c.routine for c in calls} == {"CgReceiveFrame"}
    # and the read is exactly one frame
    assert re.search(r"SocketReceive\s+cg_client\s+\\RawData:=cg_rx\s+\\ReadNoOfBytes:=CG_SPEED_FRAME_SIZE",
                     SERVER.read_text())


def test_speed_frame_checks_present(server: RapidFile) -> None:
    body = "\n".join(s.text for s in server.statements if s.routine == "CgReceiveFrame")
    for check in ("cg_rx_length <> CG_SPEED_LENGTH", "cg_rx_msg_type <> CG_MSG_SPEED",
                  "cg_rx_comm_type <> CG_COMM_TOPIC", "cg_rx_reply_code <> CG_REPLY_INVALID",
                  "NOT CgSeqNewer(cg_rx_seq, cg_last_seq)", "CG_VALID_FOR_MAX_MS", "CG_OVERRIDE_MAX_PERCENT"):
        assert check in body, check


# ----------------------------------------------------------------- 3. vectors per RAPID offsets


def _decode(data: bytes, call: RawCall) -> float:
    fmt = "<i" if call.kind == "int32" else "<f"
    return struct.unpack_from(fmt, data, call.index - 1)[0]


@pytest.mark.parametrize("vector", [v for v in VECTORS["valid"] if v["msg_type"] == wire.MSG_SPEED],
                         ids=lambda v: v["name"])
def test_speed_vectors_decode_per_rapid_offsets(server: RapidFile, vector: dict) -> None:
    data = bytes.fromhex(vector["hex"])
    assert len(data) == float(server.const("CG_SPEED_FRAME_SIZE"))
    header = {"length": "CG_SPEED_LENGTH", "msg_type": "CG_MSG_SPEED",
              "comm_type": "CG_COMM_TOPIC", "reply_code": "CG_REPLY_INVALID"}
    for call in (c for c in raw_calls(server) if c.buffer == "cg_rx"):
        name = _field_of_rx(call.value)
        expected = float(server.const(header[name])) if name in header else vector["fields"][name]
        assert _decode(data, call) == expected, name


@pytest.mark.parametrize("vector", [v for v in VECTORS["valid"] if v["msg_type"] == wire.MSG_JOINT_POSITION],
                         ids=lambda v: v["name"])
def test_joint_vectors_decode_per_rapid_offsets(server: RapidFile, vector: dict) -> None:
    data = bytes.fromhex(vector["hex"])
    assert len(data) == wire.JOINT_POSITION_FRAME_SIZE
    for call in (c for c in raw_calls(server) if c.buffer == "cg_tx"):
        if call.value.startswith("CG_"):
            expected = float(server.const(call.value))
        else:
            name = _field_of_tx(call.value)
            if name == "seq":
                expected = vector["fields"]["seq"]
            else:
                expected = vector["fields"]["positions_rad"][int(name[len("positions_rad["):-1])]
        assert _decode(data, call) == expected, call.value


# ----------------------------------------------------------------- 4. one place, one send


def test_degrees_to_radians_in_one_place(server: RapidFile) -> None:
    uses_pi = {s.routine for s in server.statements if re.search(r"\bpi\b", s.text)}
    assert uses_pi == {"CgJointsToRad"}
    uses_cjointt = {s.routine for s in server.statements if "CJointT" in s.text}
    assert uses_cjointt == {"CgSendJoints"}
    conversions = [s for s in server.statements if re.search(r"\*\s*pi\s*/\s*180", s.text)]
    assert len(conversions) == wire.N_ROBOT_JOINTS


def test_one_socket_send_per_frame(server: RapidFile) -> None:
    sends = [s for s in server.statements if s.text.startswith("SocketSend")]
    assert sorted(s.routine for s in sends) == ["CgSendJoints", "CgSendStatus"]
    assert [s.text for s in sends if s.routine == "CgSendStatus"] == ["SocketSend cg_client \\RawData:=cg_status_tx;"]


def test_stop_is_stopmove_all_motion_tasks(server: RapidFile) -> None:
    text = SERVER.read_text()
    assert "StopMove" not in "\n".join(s.text for s in server.statements)  # only in the halt modules
    assert sorted(r for r, _ in _statements(server, r"^CgHaltMotion;")) == ["CgStop", "CgWatchdogTrap"]
    assert re.search(r"StartMove\s+\\AllMotionTasks;", text)
    rw6, rw7 = parse_rapid(HALT_RW6), parse_rapid(HALT_RW7)
    assert [s.text for s in rw6.statements if s.routine == "CgHaltMotion"][1:] == ["StopMove \\Quick \\AllMotionTasks;"]
    assert [s.text for s in rw7.statements if s.routine == "CgHaltMotion"][1:] == ["StopMove \\AllMotionTasks;"]
    # the task starts by holding the robot
    main = [s.text for s in server.statements if s.routine == "main"]
    assert main[1].startswith("CgStop")


# ----------------------------------------------------------------- 5. what the emulator models


def _statements(rf: RapidFile, pattern: str) -> list[tuple[str, str]]:
    return [(s.routine, s.text) for s in rf.statements if re.search(pattern, s.text, re.I)]


_ROUTINE_HEADER = re.compile(r"^(LOCAL\s+)?(PROC|FUNC|TRAP)\b", re.I)


def _body(rf: RapidFile, routine: str) -> list[str]:
    """The statements of ``routine`` after its header."""
    return [s.text for s in rf.statements if s.routine == routine and not _ROUTINE_HEADER.match(s.text)]


def test_every_timer_is_a_clock_restarted_when_armed(server: RapidFile) -> None:
    # the clocks of ServerTiming (v2) and AckGate, and nothing else: no clock from task start
    clocks = {n for n, (storage, type_, _) in server.declarations.items() if type_ == "clock"}
    assert clocks == {"cg_frame_clock", "cg_joint_clock", "cg_ack_clock", "cg_beat_clock"}
    reads = {(r, re.search(r"ClkRead\((\w+)", t).group(1)) for r, t in _statements(server, r"ClkRead\(")}
    assert reads == {("CgServe", "cg_frame_clock"), ("CgReceiveFrame", "cg_frame_clock"),
                     ("CgWatchdogTrap", "cg_frame_clock"),
                     ("CgJointTick", "cg_joint_clock"), ("CgWatchAck", "cg_ack_clock"),
                     ("CgProgramState", "cg_beat_clock")}
    restarts = {(r, t.split()[1].rstrip(";")) for r, t in _statements(server, r"^ClkReset\b")}
    starts = {(r, t.split()[1].rstrip(";")) for r, t in _statements(server, r"^ClkStart\b")}
    assert restarts == starts == {("CgReceiveFrame", "cg_frame_clock"), ("CgAccept", "cg_joint_clock"),
                                  ("CgJointTick", "cg_joint_clock"), ("CgWatchAck", "cg_ack_clock"),
                                  ("main", "cg_ack_clock"), ("CgProgramState", "cg_beat_clock")}
    # every reading is compared with a span of at most a second, never added to a time of day
    for routine, text in _statements(server, r"ClkRead\("):
        assert "HighRes" in text
        assert not re.search(r"ClkRead\([^)]*\)\s*[+-]", text), (routine, text)
    assert float(server.const("CG_VALID_FOR_MAX_MS")) / 1000 <= float(server.const("CG_CLOCK_SPAN_S"))
    times = {n for n, (_, type_, _) in server.declarations.items() if type_ == "num" and n.endswith("_s")}
    assert times == {"cg_joint_period_s", "cg_reaction_s", "cg_valid_for_s", "cg_joint_due_s",
                     "cg_poll_s", "cg_clock_span_s", "cg_retry_s", "cg_beat_timeout_s", "cg_watchdog_s"}


def test_deadline_and_joint_schedule_statements_match_the_model(server: RapidFile) -> None:
    frame = "\n".join(_body(server, "CgReceiveFrame"))
    assert "gap := (NOT cg_have_deadline) OR (ClkRead(cg_frame_clock \\HighRes) > cg_valid_for_s);" in frame
    assert "cg_valid_for_s := cg_rx_valid_for_ms / 1000;" in frame
    serve = "\n".join(_body(server, "CgServe"))
    assert "IF ClkRead(cg_frame_clock \\HighRes) > cg_valid_for_s THEN" in serve
    assert "WaitTime CG_POLL_S;" in serve
    tick = _body(server, "CgJointTick")
    assert tick[:5] == [
        "VAR num elapsed_s;",
        "elapsed_s := ClkRead(cg_joint_clock \\HighRes);",
        "IF elapsed_s < cg_joint_due_s RETURN;",
        "cg_joint_due_s := cg_joint_due_s + cg_joint_period_s;",
        "IF cg_joint_due_s < elapsed_s cg_joint_due_s := elapsed_s + cg_joint_period_s;",
    ]
    assert "IF elapsed_s >= CG_CLOCK_SPAN_S THEN" in tick and "cg_joint_due_s := cg_joint_due_s - elapsed_s;" in tick


def test_resume_waits_for_the_acknowledged_override(server: RapidFile) -> None:
    starts = _statements(server, r"^StartMove\b")
    assert [r for r, _ in starts] == ["CgTryStart"]
    try_start = _body(server, "CgTryStart")
    assert try_start[0] == "IF (cg_override_ack < 0) OR (cg_ack_ceiling > cg_override_pct) RETURN;"
    watch = _body(server, "CgWatchAck")
    assert watch == [  # rapid_task.AckGate.observe
        "IF cg_override_ack <> cg_ack_seen THEN",
        "cg_ack_seen := cg_override_ack;",
        "IF cg_ack_seen > cg_ack_ceiling cg_ack_ceiling := cg_ack_seen;",
        "ClkReset cg_ack_clock;",
        "ClkStart cg_ack_clock;",
        "cg_ack_settled := FALSE;",
        "IF NOT cg_ack_settled THEN",
        "IF ClkRead(cg_ack_clock \\HighRes) >= cg_reaction_s THEN",
        "cg_ack_settled := TRUE;",
        "cg_ack_ceiling := cg_ack_seen;",
    ]
    # every stop orders override 0; a resume only orders the commanded override
    stop = _body(server, "CgStop")
    assert "IF cg_override_pct <> 0 cg_override_pct := 0;" in stop
    resume = _body(server, "CgResume")
    assert not any("StartMove" in t for t in resume) and "cg_resume_pending := TRUE;" in resume
    writes = {r for r, _ in _statements(server, r"^(IF .*)?cg_override_pct\s*:=")}
    assert writes == {"CgReceiveFrame", "CgStop", "CgResume"}
    assert not _statements(server, r"^cg_override_ack\s*:=")  # only the motion task writes it


def test_motion_task_acknowledges_right_after_speedrefresh(motion: RapidFile) -> None:
    apply = _body(motion, "CgApplyOverride")
    i = next(i for i, t in enumerate(apply) if t.startswith("SpeedRefresh"))
    assert apply[i] == "SpeedRefresh override_percent;"
    assert apply[i + 1] == "cg_override_ack := override_percent;"
    assert float(motion.const("CG_REAPPLY_S")) == rapid_task.REAPPLY_PERIOD_S
    init = _body(motion, "CgSpeedInit")
    assert "ITimer CG_REAPPLY_S, cg_reapply_int;" in init and init[-1] == "CgApplyOverride;"
    reapply = _body(motion, "CgReapplyTrap")
    assert reapply[0] == "IF cg_override_ack <> cg_override_pct CgApplyOverride;"
    assert _body(motion, "CgSpeedRestart") == ["CgApplyOverride;"]
    # the only writer of the acknowledgement is the routine that calls SpeedRefresh
    assert {r for r, _ in _statements(motion, r"^cg_override_ack\s*:=")} == {"CgApplyOverride"}


def test_ack_pers_declared_identically_in_both_tasks(server: RapidFile, motion: RapidFile) -> None:
    assert server.declarations["cg_override_ack"] == motion.declarations["cg_override_ack"]
    assert server.declarations["cg_override_ack"][0] == "PERS"


def test_site_settings_are_task_pers() -> None:
    text = SERVER.read_text()
    for name in ("cg_port", "cg_joint_period_s", "cg_resume_frames", "cg_bind_address", "cg_reaction_s"):
        assert re.search(rf"^\s*TASK PERS \w+ {name} :=", text, re.M), name


def test_main_error_handler_waits_and_logs_once(server: RapidFile) -> None:
    text = SERVER.read_text()
    handler = text[text.index("    ERROR", text.index("PROC main()")):text.index("ENDPROC", text.index("PROC main()"))]
    assert "WaitTime CG_RETRY_S;" in handler and "ExitCycle;" in handler
    assert handler.index("WaitTime CG_RETRY_S;") < handler.index("ExitCycle;")
    assert "IF ERRNO <> cg_last_errno THEN" in handler
    assert float(server.const("CG_RETRY_S")) >= 1


_STATUS_FIELD_OF = {
    "CG_CONTROLLER_STATUS_LENGTH": "length", "CG_MSG_CONTROLLER_STATUS": "msg_type",
    "CG_COMM_TOPIC": "comm_type", "CG_REPLY_INVALID": "reply_code", "cg_status_seq": "seq",
    "cg_override_ack": "applied_override_percent", "cg_override_pct": "commanded_override_percent",
    "program_state": "program_state", "held": "held", "settled": "settled",
}


def test_controller_status_packing_matches_wire_layout(server: RapidFile) -> None:
    calls = [c for c in raw_calls(server) if c.buffer == "cg_status_tx"]
    got = [(c.index - 1, _STATUS_FIELD_OF[c.value], c.kind) for c in calls]
    want = [(f.offset, f.name, f.kind) for f in wire.CONTROLLER_STATUS_LAYOUT]
    assert got == want
    assert {c.routine for c in calls} == {"CgSendStatus"}
    # one status after every CG_STATUS_EVERY_N_JOINT_FRAMES joint frames, from the joint tick
    assert [r for r, _ in _statements(server, r"^CgSendStatus;")] == ["CgJointTick"]


@pytest.mark.parametrize("vector", [v for v in VECTORS["valid"] if v["msg_type"] == wire.MSG_CONTROLLER_STATUS],
                         ids=lambda v: v["name"])
def test_status_vectors_decode_per_rapid_offsets(server: RapidFile, vector: dict) -> None:
    data = bytes.fromhex(vector["hex"])
    assert len(data) == float(server.const("CG_CONTROLLER_STATUS_LENGTH")) + 4
    for call in (c for c in raw_calls(server) if c.buffer == "cg_status_tx"):
        name = _STATUS_FIELD_OF[call.value]
        expected = float(server.const(call.value)) if call.value.startswith("CG_") else vector["fields"][name]
        assert _decode(data, call) == expected, name


def test_program_state_from_the_motion_heartbeat(server: RapidFile, motion: RapidFile) -> None:
    assert _body(server, "CgProgramState") == [  # rapid_task.ProgramWatch.state
        "IF cg_motion_beat <> cg_beat_seen THEN",
        "cg_beat_seen := cg_motion_beat;",
        "ClkReset cg_beat_clock;",
        "ClkStart cg_beat_clock;",
        "RETURN CG_PROGRAM_RUNNING;",
        "IF cg_beat_seen < 0 RETURN CG_PROGRAM_UNKNOWN;",
        "IF ClkRead(cg_beat_clock \\HighRes) < CG_BEAT_TIMEOUT_S RETURN CG_PROGRAM_RUNNING;",
        "RETURN CG_PROGRAM_STOPPED;",
    ]
    assert _body(motion, "CgReapplyTrap")[1:] == ["cg_motion_beat := cg_motion_beat + 1;",
                                                  "IF cg_motion_beat >= CG_BEAT_WRAP cg_motion_beat := 0;"]
    assert float(motion.const("CG_BEAT_WRAP")) == rapid_task.BEAT_WRAP
    assert server.declarations["cg_motion_beat"] == motion.declarations["cg_motion_beat"]


def test_watchdog_trap_checks_the_deadline_whatever_the_loop_does(server: RapidFile) -> None:
    main = _body(server, "main")
    assert "ITimer CG_WATCHDOG_S, cg_watchdog_int;" in main and "CONNECT cg_watchdog_int WITH CgWatchdogTrap;" in main
    assert main.index("ITimer CG_WATCHDOG_S, cg_watchdog_int;") < main.index("CgListen;")
    trap = _body(server, "CgWatchdogTrap")
    assert "IF ClkRead(cg_frame_clock \\HighRes) > cg_valid_for_s THEN" in trap and "CgHaltMotion;" in trap
    assert float(server.const("CG_WATCHDOG_S")) * 1000 < wire.DEFAULT_VALID_FOR_MS


# ----------------------------------------------------------------- 6. controller-side details (issue 18)


def test_a_startmove_error_is_its_own_event_not_a_cannot_unpack(server: RapidFile) -> None:
    """StartMove runs only in CgTryStart, which has its own ERROR handler and event log text;
    the frame reader's "cannot unpack" handler can never see a StartMove error."""
    text = SERVER.read_text()
    body = text[text.index("LOCAL PROC CgTryStart()"):text.index("ENDPROC", text.index("LOCAL PROC CgTryStart()"))]
    assert "StartMove" in body and "\n    ERROR\n" in body
    handler = body[body.index("\n    ERROR\n"):]
    assert '"cellguard: StartMove failed"' in handler and "IF ERRNO <> cg_last_errno THEN" in handler
    assert "cannot unpack" not in body
    assert {r for r, t in _statements(server, r"cannot unpack")} == {"CgReceiveFrame"}
    # nothing the frame reader calls starts the robot
    called = {t.split()[0].rstrip(";") for t in _body(server, "CgReceiveFrame")}
    for routine in called & set(server.routines):
        assert not any("StartMove" in t or t.startswith("CgTryStart") for t in _body(server, routine)), routine
    assert not any(t.startswith("CgTryStart") for t in _body(server, "CgReceiveFrame"))


@pytest.mark.parametrize("path", [SERVER, MOTION], ids=lambda p: p.name)
def test_every_connect_follows_an_idelete(path: Path) -> None:
    """RobotWare 7.21 raises ERR_ALRDYCNT for a CONNECT of an interrupt still connected (after
    ExitCycle, or CgSpeedInit called twice): each CONNECT comes right after IDelete of it."""
    rf = parse_rapid(path)
    texts = [s.text for s in rf.statements]
    connects = [i for i, t in enumerate(texts) if t.startswith("CONNECT")]
    assert connects
    for i in connects:
        intnum = texts[i].split()[1]
        assert texts[i - 1] == f"IDelete {intnum};", texts[i - 1:i + 1]


def test_main_error_handler_cannot_spin(server: RapidFile) -> None:
    """A bad bind address or a busy port: the robot stays stopped, one event log entry per kind
    of error (cg_last_errno survives ExitCycle: RAPID variables keep their values across it),
    a wait before the retry."""
    text = SERVER.read_text()
    main = text[text.index("PROC main()"):text.index("ENDPROC", text.index("PROC main()"))]
    handler = main[main.index("    ERROR"):]
    lines = [ln.strip() for ln in handler.splitlines() if ln.strip() and not ln.strip().startswith("!")]
    assert lines[1].startswith("CgStop ")  # the safe state first
    i_if, i_write = lines.index("IF ERRNO <> cg_last_errno THEN"), next(i for i, ln in enumerate(lines) if ln.startswith("ErrWrite"))
    assert i_if < i_write < lines.index("cg_last_errno := ERRNO;") < lines.index("ENDIF")
    assert lines[-2:] == ["WaitTime CG_RETRY_S;", "ExitCycle;"]
    # cg_last_errno is a task variable (not reset by a loop of main), cleared only by a connect
    assert server.declarations["cg_last_errno"][0] == "VAR"
    assert {r for r, _ in _statements(server, r"^cg_last_errno\s*:=\s*0;")} == {"CgAccept"}


def test_wire_md_says_what_the_controller_cannot_do_and_the_gateway_does_instead() -> None:
    wire_md = (ROOT / "proto" / "WIRE.md").read_text()
    assert "**The controller cannot turn Nagle off.**" in wire_md
    assert "TCP_NODELAY" in wire_md and "TCP_QUICKACK" in wire_md
    link = (ROOT / "services" / "cellguard_abb_gateway" / "controller_link.py").read_text()
    assert "socket.TCP_NODELAY" in link and "socket.TCP_QUICKACK" in link
    assert not re.search(r"nodelay|setsockopt|socketoption", SERVER.read_text(), re.I)  # RAPID has none
    # reply_code: simple_message's INVALID (0) for a topic, in WIRE.md, wire.py and RAPID
    assert "simple_message ReplyType INVALID" in wire_md
    assert wire.REPLY_INVALID == 0 and "CG_REPLY_INVALID" in RAPID_CONSTANTS
    assert "CG_REPLY_OK" not in SERVER.read_text()


def _robotware_table() -> str:
    text = (RAPID_DIR / "README.md").read_text()
    start = text.index("## RobotWare versions")
    return text[start:text.index("\n## ", start + 1)]


def test_every_instruction_and_optional_argument_is_in_the_robotware_table() -> None:
    """Each RAPID built-in (instruction, function) and optional argument the modules use has a
    row in rapid/README.md's RobotWare table, with what is known of it on RW 6 and RW 7."""
    table = _robotware_table().lower()
    cells = " ".join(re.findall(r"`([^`]*)`", table))
    words = set(re.findall(r"[a-z_]\w*", cells))
    switches = set(re.findall(r"\\\s*([a-z_]\w*)", cells))
    plain_data = {"num", "dnum", "bool", "string", "clock", "intnum", "socketdev", "rawbytes", "jointtarget",
                  "robjoint", "true", "false", "pi", "errno", "wait_max", "socket_closed", "err_sock_closed",
                  "err_sock_timeout", "return", "with", "dint", "float4", "egmident", "rob_1", "tool0", "wobj0"}
    import test_egm
    known = RAPID_BUILTINS | test_egm.EGM_RAPID_WORDS
    missing_words, missing_switches = set(), set()
    for path in sorted(p for p in RAPID_DIR.iterdir() if p.suffix in (".mod", ".sys")):
        for st in parse_rapid(path).statements:
            text = STRING.sub('""', st.text)
            for ident in IDENT.findall(SWITCH_OR_OPTIONAL_ARG.sub(" ", text)):
                low = ident.lower()
                if low in known and low not in plain_data and low not in words:
                    missing_words.add(f"{path.name}: {ident}")
            for m in SWITCH_OR_OPTIONAL_ARG.finditer(text):
                name = m.group(0).lstrip("\\").strip().lower()
                if name not in switches:
                    missing_switches.add(f"{path.name}: \\{name}")
    assert not missing_words and not missing_switches, (sorted(missing_words), sorted(missing_switches))
    # the RW 7 halt module avoids what RW 7.21 refused
    assert "refused" in table and "\\Quick" not in HALT_RW7.read_text().split("PROC")[1]
