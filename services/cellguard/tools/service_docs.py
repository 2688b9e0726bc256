"""Each service's README (``services/<package>/README.md``), rendered from its code.

One place for each fact: a service's behaviour, inputs, outputs and failure behaviour are in
its main module's docstring (``Behaviour:``, ``Inputs:``, ``Outputs:``, ``Failure behaviour:``),
its settings in its settings dataclass (name, default, and the help text: the field's
``metadata["help"]`` or the comment after it). This module renders them into the five fixed
sections, with a link to each hand-written Markdown file beside the README (``notes``: longer
prose than a docstring holds, e.g. ``cellguard_mocap/TRACKERS.md``); ``tests/test_service_docs.py`` fails when a README differs from its rendering, so a
changed docstring or setting is a changed README. After changing either:

    .venv/bin/python -m cellguard.tools.service_docs --write
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import re
import sys
from pathlib import Path

from cellguard.runtime.config import settings_help

SERVICES_DIR = Path(__file__).resolve().parents[2]
# service name (config section, console script cellguard-<name>) -> (package, main module, settings class)
SERVICES = {
    "mocap": ("cellguard_mocap", "cellguard_mocap.main", "cellguard_mocap.main:MocapSettings"),
    "joints": ("cellguard_joints", "cellguard_joints.main", "cellguard_joints.main:JointsSettings"),
    "distance": ("cellguard_distance", "cellguard_distance.main", "cellguard_distance.main:DistanceSettings"),
    "governor": ("cellguard_governor", "cellguard_governor.main", "cellguard_governor.settings:GovernorSettings"),
    "recorder": ("cellguard_recorder", "cellguard_recorder.main", "cellguard_recorder.main:RecorderSettings"),
    "abb-gateway": ("cellguard_abb_gateway", "cellguard_abb_gateway.main",
                    "cellguard_abb_gateway.main:GatewaySettings"),
}
SECTIONS = ("Behaviour", "Inputs", "Outputs", "Failure behaviour")
_LABEL = re.compile(r"(?:(?<=\n)|(?<=\. )|^)(Behaviour|Inputs|Outputs|Failure behaviour):\s")


def docstring_sections(doc: str) -> tuple[str, dict[str, str]]:
    """(title line, {section: text}) of a main module's docstring."""
    title, _, rest = doc.strip().partition("\n")
    parts = _LABEL.split(rest.strip())
    out: dict[str, str] = {}
    for label, text in zip(parts[1::2], parts[2::2]):
        out[label] = out.get(label, "") + (" " if label in out else "") + " ".join(text.split())
    return title.strip(), out


def _markdown(text: str) -> str:
    return text.replace("``", "`").replace("|", "\\|")


def _default(f: dataclasses.Field) -> str:
    if f.default is not dataclasses.MISSING:
        v = f.default
    elif f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        v = f.default_factory()  # type: ignore[misc]
    else:
        return "(required)"
    text = repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


def settings_rows(cls) -> list[tuple[str, str, str]]:
    helps = settings_help(cls)
    return [(f.name, _default(f), helps[f.name]) for f in dataclasses.fields(cls)]


def _load(spec: str):
    module, _, attr = spec.partition(":")
    return getattr(importlib.import_module(module), attr)


def notes(service: str) -> list[str]:
    """The hand-written Markdown files beside a service's README (names, sorted)."""
    folder = SERVICES_DIR / SERVICES[service][0]
    return sorted(p.name for p in folder.glob("*.md") if p.name != "README.md")


def render(service: str) -> str:
    package, main_module, settings_spec = SERVICES[service]
    title, sections = docstring_sections(importlib.import_module(main_module).__doc__ or "")
    cls = _load(settings_spec)
    lines = [f"# cellguard-{service}", "",
             f"<!-- Rendered by `python -m cellguard.tools.service_docs --write` from {main_module}'s docstring and "
             f"{settings_spec.replace(':', '.')}: edit those, then render again (tests/test_service_docs.py "
             "checks). -->", "", _markdown(title.split(":", 1)[-1].strip()).rstrip(".") + ".", ""]
    if notes(service):
        lines += ["Longer notes, written by hand beside this file: "
                  + ", ".join(f"[{name}]({name})" for name in notes(service)) + ".", ""]
    for name in ("Behaviour", "Inputs", "Outputs"):
        lines += [f"## {name}", "", _markdown(sections.get(name, "(not documented in the module)")), ""]
    lines += ["## Configuration", "",
              f"Each setting is a key of the `{service}` section of the cellguard configuration file "
              f"(`-c FILE`, JSON5), an environment variable `CELLGUARD_{service.upper().replace('-', '_')}_<NAME>`, "
              f"and a flag `--<name-with-dashes>`; a flag wins over the environment, the environment over the "
              f"file. The bus options (`--mode`, `--connect`, `--listen`, `--cell`, `--robot`, ...) and the process "
              f"options (`--rt-priority`, `--cpu-latency-us`, `--log-format`) are common to every service: "
              f"`cellguard-{service} --help`, [docs/configuration.md](../../docs/configuration.md).", "",
              "| setting | default | meaning |", "| --- | --- | --- |"]
    for name, default, help_text in settings_rows(cls):
        lines.append(f"| `{name}` | `{_markdown(default)}` | {_markdown(help_text)} |")
    lines += ["", "## Failure behaviour", "", _markdown(sections.get("Failure behaviour", "(not documented in the module)")), ""]
    return "\n".join(lines)


def readme_path(service: str) -> Path:
    return SERVICES_DIR / SERVICES[service][0] / "README.md"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="render each service's README from its code")
    ap.add_argument("--write", action="store_true", help="write them (default: list those out of date)")
    args = ap.parse_args(argv)
    stale = []
    for service in SERVICES:
        text, path = render(service), readme_path(service)
        if args.write:
            path.write_text(text, encoding="utf-8")
        elif not path.exists() or path.read_text(encoding="utf-8") != text:
            stale.append(str(path))
    if stale:
        print("out of date (python -m cellguard.tools.service_docs --write): " + ", ".join(stale), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
