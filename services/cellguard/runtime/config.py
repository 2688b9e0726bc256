"""One CLI vocabulary and one configuration precedence for every service.

Precedence, lowest first: dataclass defaults < JSON5 file (``-c/--config``) < environment
< command-line flags.

The JSON5 file may hold ``cell``, ``robot``, a ``zenoh`` object (a Zenoh configuration, merged
into the session's), and one object per service named like the service (``mocap``,
``governor``, ``abb-gateway`` ...) whose keys are that service's setting names.

Environment: ``CELLGUARD_CELL``, ``CELLGUARD_ROBOT``, ``CELLGUARD_MODE``,
``CELLGUARD_CONNECT`` and ``CELLGUARD_LISTEN`` (comma-separated endpoints), ``ZENOH_CONFIG``
(a Zenoh configuration file), and ``CELLGUARD_<SERVICE>_<SETTING>`` for each setting, e.g.
``CELLGUARD_GOVERNOR_D_STOP_M=0.05``.

Flags: the Zenoh flags as zenoh's own tools spell them (``-m/--mode``, ``-e/--connect``,
``-l/--listen``, ``-c/--config``, ``--no-multicast-scouting``), ``--cell``, ``--robot``, and
one ``--setting-name`` flag per field of the service's settings dataclass.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import os
import re
import typing
from dataclasses import dataclass, field, fields

import json5

from cellguard.runtime.logs import setup_logging
from cellguard.runtime.process import install_stop_handlers

DEFAULT_CELL = "cell1"
DEFAULT_ROBOT = "irb120"
DEFAULT_ZENOH_PORT = 7447


class ConfigError(ValueError):
    """A configuration value that cannot be used; the message names the setting and its source."""


@dataclass(frozen=True)
class BusSettings:
    """Where the service is on the bus."""

    cell: str = DEFAULT_CELL
    robot: str = DEFAULT_ROBOT
    mode: str = "peer"                       # peer | client | router
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = False         # off: endpoints are explicit
    zenoh_config_file: str = ""              # a Zenoh JSON5 config file
    zenoh: dict = field(default_factory=dict, compare=False, hash=False)  # from the cellguard config file

    def __post_init__(self):
        if self.mode not in ("peer", "client", "router"):
            raise ConfigError(f"mode {self.mode!r}: must be one of peer, client, router")
        for name in ("cell", "robot"):
            value = getattr(self, name)
            if not value or any(c in value for c in "/*$?#@ "):
                raise ConfigError(f"{name} {value!r}: must be a non-empty key chunk without / * $ ? # @ or spaces")


@dataclass(frozen=True)
class ProcessSettings:
    """How the service's process runs (applied by ``cellguard.runtime.process`` when the
    service starts). Spelled in the file, the environment and the flags as before they left
    ``BusSettings``: ``rt_priority``, ``CELLGUARD_RT_PRIORITY``, ``--rt-priority`` and so on."""

    rt_priority: int = 0                     # SCHED_FIFO priority 1..99, 0 = normal scheduling
    cpu_latency_us: int = -1                 # PM QoS CPU wake-up latency request (us), -1 = none
    log_format: str = "text"                 # text | json (one object per line: journald, Loki)

    def __post_init__(self):
        if not 0 <= self.rt_priority <= 99:
            raise ConfigError(f"rt_priority {self.rt_priority}: must be within 0..99 (0 = normal scheduling)")
        if self.log_format not in ("text", "json"):
            raise ConfigError(f"log_format {self.log_format!r}: must be text or json")
        if not -1 <= self.cpu_latency_us <= 100_000:
            raise ConfigError(f"cpu_latency_us {self.cpu_latency_us}: must be within 0..100000 us (-1 = no request)")


def _env_name(service: str, setting: str) -> str:
    return "CELLGUARD_" + (service + "_" + setting).upper().replace("-", "_")


def _flag_name(setting: str) -> str:
    return "--" + setting.replace("_", "-")


def _base_type(tp):
    origin = typing.get_origin(tp)
    if origin is typing.Union or str(origin) == "types.UnionType":
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return _base_type(args[0])
    return tp


def _convert(value, tp, *, name: str, source: str):
    """Convert a value read from a file, the environment or a flag to the field's type."""
    tp = _base_type(tp)
    origin = typing.get_origin(tp)
    try:
        if tp is bool:
            if isinstance(value, bool):
                return value
            text = str(value).strip().lower()
            if text in ("1", "true", "yes", "on"):
                return True
            if text in ("0", "false", "no", "off"):
                return False
            raise ValueError(f"not a boolean: {value!r}")
        if tp is int:
            if isinstance(value, bool):
                raise ValueError("a boolean is not an integer")
            return int(value)
        if tp is float:
            if isinstance(value, bool):
                raise ValueError("a boolean is not a number")
            return float(value)
        if tp is str:
            return str(value)
        if origin is tuple or tp is tuple:
            if isinstance(value, str):
                text = value.strip()
                value = json5.loads(text) if text.startswith("[") else [v for v in text.split(",") if v.strip()]
            args = typing.get_args(tp)
            item_tp = args[0] if args else str
            if item_tp is Ellipsis:
                item_tp = str
            return tuple(_convert(v, item_tp, name=name, source=source) for v in value)
        if origin is dict or tp is dict:
            if isinstance(value, str):
                value = json5.loads(value)
            if not isinstance(value, dict):
                raise ValueError("not an object")
            return dict(value)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"setting {name!r} from {source}: {exc}") from None
    return value


def _field_types(cls) -> dict:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in fields(cls)}


def _build(cls, layers: list[tuple[str, dict]]):
    """Instantiate a frozen dataclass from layered dicts (later layers win)."""
    types = _field_types(cls)
    values: dict = {}
    for source, layer in layers:
        for name, raw in layer.items():
            if name not in types:
                raise ConfigError(f"unknown setting {name!r} from {source}; valid settings: {sorted(types)}")
            values[name] = _convert(raw, types[name], name=name, source=source)
    try:
        return cls(**values)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{cls.__name__}: {exc}") from None


def add_bus_flags(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("bus (Zenoh)")
    g.add_argument("-m", "--mode", choices=["peer", "client", "router"], help="Zenoh session mode (default peer)")
    g.add_argument("-e", "--connect", action="append", metavar="ENDPOINT", help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("-l", "--listen", action="append", metavar="ENDPOINT", help="endpoint to listen on (repeatable)")
    g.add_argument("-c", "--config", metavar="FILE", help="cellguard JSON5 configuration file")
    g.add_argument("--no-multicast-scouting", dest="multicast_scouting", action="store_const", const=False, default=None,
                   help="disable multicast scouting (the default)")
    g.add_argument("--multicast-scouting", dest="multicast_scouting", action="store_const", const=True,
                   help="enable multicast scouting")
    g.add_argument("--cell", help=f"cell name in key expressions (default {DEFAULT_CELL})")
    g.add_argument("--robot", help=f"robot name in key expressions (default {DEFAULT_ROBOT})")
    g = parser.add_argument_group("process")
    g.add_argument("--rt-priority", type=int, help="run with SCHED_FIFO at this priority (1..99; needs root "
                                                   "or CAP_SYS_NICE; default 0 = normal scheduling)")
    g.add_argument("--cpu-latency-us", type=int, help="hold a PM QoS request for CPU wake-up latency <= this (us) "
                                                      "while running (/dev/cpu_dma_latency, Linux, root; 0 keeps "
                                                      "idle CPUs out of deep sleep states; default -1 = no request)")
    g.add_argument("--log-format", choices=["text", "json"],
                   help="log lines on stderr as text (default) or one JSON object each (journald, Loki); "
                        "Zenoh's own log, at the level RUST_LOG sets, comes out the same way")


def settings_help(settings_cls) -> dict[str, str]:
    """Each setting's help text: the field's ``metadata["help"]``, else the comment after the
    field in the dataclass's source, else the comment block right above it (one place: the
    dataclass; ``--help`` and the service READMEs, cellguard.tools.service_docs, both read it here)."""
    comments: dict[str, str] = {}
    try:
        src = inspect.getsource(settings_cls)
    except (OSError, TypeError):
        src = ""
    above: list[str] = []                     # a comment block right above a field
    for line in src.splitlines():
        stripped = line.strip()
        if stripped.startswith("#"):
            above.append(stripped.lstrip("#").strip())
            continue
        m = re.match(r"^\s+(\w+)\s*:[^#]*?(?:#\s*(.+))?$", line)
        if m and "=" in line and not stripped.startswith(("def ", "@", "class ")):
            text = (m.group(2) or "").strip() or " ".join(t for t in above if not t.startswith("----"))
            if text:
                comments[m.group(1)] = text
        above = []
    return {f.name: (f.metadata.get("help") if f.metadata else None) or comments.get(f.name, "")
            for f in fields(settings_cls)}


def add_settings_flags(parser: argparse.ArgumentParser, settings_cls, *, skip=()) -> None:
    g = parser.add_argument_group("settings")
    types = _field_types(settings_cls)
    helps = settings_help(settings_cls)
    for f in fields(settings_cls):
        if f.name in skip:
            continue
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        help_text = helps[f.name].replace("%", "%%")    # argparse formats help with %
        g.add_argument(_flag_name(f.name), dest="setting_" + f.name, default=None, metavar=_base_type(types[f.name]).__name__.upper()
                       if isinstance(_base_type(types[f.name]), type) else "VALUE",
                       help=f"{help_text} (default {default!r})".strip())


def read_config_file(path: str) -> dict:
    try:
        with open(path, encoding="utf-8") as fh:
            data = json5.load(fh)
    except OSError as exc:
        raise ConfigError(f"config file {path}: {exc.strerror}") from None
    except ValueError as exc:
        raise ConfigError(f"config file {path}: not valid JSON5: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path}: top level must be an object")
    return data


def load_settings(service: str, settings_cls, *, file_data: dict | None = None, env=None, flags: dict | None = None):
    """Build a service's settings with the documented precedence."""
    env = os.environ if env is None else env
    layers: list[tuple[str, dict]] = []
    section = (file_data or {}).get(service, {})
    if not isinstance(section, dict):
        raise ConfigError(f"config file section {service!r} must be an object")
    layers.append((f"config file section {service!r}", section))
    env_layer = {}
    for f in fields(settings_cls):
        name = _env_name(service, f.name)
        if name in env:
            env_layer[f.name] = env[name]
    layers.append(("environment", env_layer))
    layers.append(("flags", {k: v for k, v in (flags or {}).items() if v is not None}))
    return _build(settings_cls, layers)


BUS_FILE_KEYS = ("cell", "robot")
BUS_ENV_KEYS = ("cell", "robot", "mode", "connect", "listen")
BUS_FLAG_KEYS = ("cell", "robot", "mode", "connect", "listen", "multicast_scouting")
PROCESS_KEYS = tuple(f.name for f in fields(ProcessSettings))   # file, CELLGUARD_<KEY> and flags alike


def load_bus(args: argparse.Namespace, *, file_data: dict | None = None, env=None) -> BusSettings:
    env = os.environ if env is None else env
    file_data = file_data or {}
    file_layer = {k: file_data[k] for k in BUS_FILE_KEYS if k in file_data}
    if "zenoh" in file_data:
        file_layer["zenoh"] = file_data["zenoh"]
    env_layer = _env_layer(BUS_ENV_KEYS, env)
    if "ZENOH_CONFIG" in env:
        env_layer["zenoh_config_file"] = env["ZENOH_CONFIG"]
    return _build(BusSettings, [("config file", file_layer), ("environment", env_layer),
                                ("flags", _flag_layer(BUS_FLAG_KEYS, args))])


def load_process(args: argparse.Namespace, *, file_data: dict | None = None, env=None) -> ProcessSettings:
    env = os.environ if env is None else env
    file_layer = {k: v for k, v in (file_data or {}).items() if k in PROCESS_KEYS}
    return _build(ProcessSettings, [("config file", file_layer), ("environment", _env_layer(PROCESS_KEYS, env)),
                                    ("flags", _flag_layer(PROCESS_KEYS, args))])


def _env_layer(names, env) -> dict:
    return {name: env["CELLGUARD_" + name.upper()] for name in names if "CELLGUARD_" + name.upper() in env}


def _flag_layer(names, args: argparse.Namespace) -> dict:
    return {name: getattr(args, name) for name in names if getattr(args, name, None) is not None}


@dataclass(frozen=True)
class ServiceCommandLine:
    """A service's command line, read: where it is on the bus, how its process runs, and its
    own settings."""

    bus: BusSettings
    process: ProcessSettings
    settings: object


def parse_service_command_line(service: str, settings_cls, argv=None, *, description: str = "") -> ServiceCommandLine:
    """Parse a service's command line (exit 2 naming the setting and its source when a value
    cannot be used); logging is set up in the format asked for."""
    install_stop_handlers()   # first: a stop request during start-up is kept, not lost
    parser = argparse.ArgumentParser(prog=f"cellguard-{service}", description=description)
    add_bus_flags(parser)
    add_settings_flags(parser, settings_cls)
    args = parser.parse_args(argv)
    try:
        file_data = read_config_file(args.config) if args.config else {}
        bus = load_bus(args, file_data=file_data)
        process = load_process(args, file_data=file_data)
        flags = {k[len("setting_"):]: v for k, v in vars(args).items() if k.startswith("setting_")}
        settings = load_settings(service, settings_cls, file_data=file_data, flags=flags)
    except ConfigError as exc:
        parser.exit(2, f"cellguard-{service}: configuration error: {exc}\n")
    setup_logging(f"cellguard-{service}", process.log_format)   # with Zenoh's own log (RUST_LOG)
    return ServiceCommandLine(bus, process, settings)


def parse_service_args(service: str, settings_cls, argv=None, *, description: str = ""):
    """(BusSettings, settings) of a service's command line, as before ``ProcessSettings``
    (``parse_service_command_line`` has all three)."""
    cmd = parse_service_command_line(service, settings_cls, argv, description=description)
    return cmd.bus, cmd.settings


def settings_json(bus: BusSettings, settings, process: ProcessSettings | None = None) -> str:
    """The effective configuration as JSON (recorded as MCAP metadata): ``bus``, ``process``
    and ``settings`` objects. (Recordings made before ``process`` existed carry its keys,
    ``rt_priority``, ``cpu_latency_us`` and ``log_format``, inside ``bus``.)"""
    def plain(obj):
        return {k: v for k, v in dataclasses.asdict(obj).items()}
    return json.dumps({"bus": plain(bus), "process": plain(process or ProcessSettings()), "settings": plain(settings)},
                      sort_keys=True, default=str)
