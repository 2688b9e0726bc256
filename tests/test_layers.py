"""The layers of the library are folders, and their rules are import-linter contracts
(pyproject.toml [tool.importlinter]) checked here in every test run:

- the math (``cellguard.core``) imports no Zenoh, no protobuf, no messages, no other layer;
- the runtime (``cellguard.runtime``) imports no math;
- the tools (``cellguard.tools``) over telemetry over the runtime, the math beside it;
- only the tools import the services (``cellguard_*``); no service imports the tools;
- the services are independent of each other.
"""

import ast
import os
import subprocess
import sys
import tomllib

from pyflakes import checker, messages

from conftest import REPO, venv_bin

CONFIG = REPO / "pyproject.toml"
LIBRARY = REPO / "services" / "cellguard"
LAYERS = {"core", "runtime", "telemetry", "tools"}
GENERATED = {"v1", "egm"}             # protoc's modules: their path is the proto package's
SHIMS = {"warmup.py", "service_docs.py"}   # old module paths kept as documented commands


def test_every_contract_is_kept():
    contracts = tomllib.loads(CONFIG.read_text())["tool"]["importlinter"]["contracts"]
    proc = subprocess.run([venv_bin("lint-imports"), "--no-cache", "--config", str(CONFIG)],
                          cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    assert f"Contracts: {len(contracts)} kept, 0 broken." in proc.stdout, proc.stdout[-2000:]


def test_the_library_is_its_layers():
    """No module at the top of the package: a new one goes into the layer whose rules it keeps."""
    entries = {p.name for p in LIBRARY.iterdir() if p.name not in ("__init__.py", "__pycache__", "models")}
    assert entries == LAYERS | GENERATED | SHIMS, sorted(entries - (LAYERS | GENERATED | SHIMS))
    for layer in LAYERS:
        assert (LIBRARY / layer / "__init__.py").read_text().startswith('"""'), f"{layer}: say what it holds"


def test_the_shim_runs_the_moved_command():
    """``python -m cellguard.warmup`` (deploy/README.md, make setup) is cellguard.core.warmup's main."""
    code = "import cellguard.warmup as shim, cellguard.core.warmup as real; print(shim.main is real.main)"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                          env={**os.environ, "CELLGUARD_NO_NUMBA": "1"})
    assert proc.stdout.strip() == "True", proc.stderr


def test_the_old_service_docs_command_still_checks_the_readmes():
    """``python -m cellguard.service_docs`` (the README's command before the layers) runs the
    moved renderer: exit 0 with every service README current."""
    proc = subprocess.run([sys.executable, "-m", "cellguard.service_docs"], capture_output=True, text=True,
                          timeout=120, cwd=REPO, env={**os.environ, "CELLGUARD_NO_NUMBA": "1"})
    assert proc.returncode == 0, proc.stderr[-2000:]


def _unexplained_local_imports(source: str) -> list[int]:
    """Line numbers of the imports inside a function that give no reason: an import is explained
    by a ``local:`` comment on its line, on the comment line right above it, or on the first
    import of the run of imports it belongs to (one comment for a group)."""
    lines = source.splitlines()
    explained: set[int] = set()
    for i, line in enumerate(lines, start=1):
        above = lines[i - 2].strip() if i > 1 else ""
        if "# local:" in line or (above.startswith("#") and "local:" in above):
            explained.add(i)
        elif (i - 1) in explained and line.strip().startswith(("import ", "from ")):
            explained.add(i)   # the same group
    bad = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for sub in ast.walk(node):
                if isinstance(sub, (ast.Import, ast.ImportFrom)) and sub.lineno not in explained:
                    bad.append(sub.lineno)
    return sorted(set(bad))


def test_function_local_imports_say_why():
    """Imports at the top of a module show its place in the graph; one inside a function is
    there only for start-up time (or an order a library imposes) and says so."""
    found = {}
    for path in sorted((REPO / "services").rglob("*.py")):
        if path.name.endswith("_pb2.py"):
            continue
        bad = _unexplained_local_imports(path.read_text(encoding="utf-8"))
        if bad:
            found[str(path.relative_to(REPO))] = bad
    assert not found, found


def test_the_local_import_rule_tells_explained_from_unexplained():
    source = ("def f():\n"
              "    # local: costs 0.4 s at import\n"
              "    import a\n"
              "    import b\n"
              "\n"
              "    import c\n"
              "    import d   # local: only --plots needs it\n")
    assert _unexplained_local_imports(source) == [6]


def test_no_undefined_names():
    """pyflakes over the package: a name used and never bound (a parameter lost in a refactor)
    fails here, not in the cell at start-up."""
    undefined = (messages.UndefinedName, messages.UndefinedLocal, messages.UndefinedExport)
    found = []
    for path in sorted((REPO / "services").rglob("*.py")):
        if path.name.endswith("_pb2.py"):
            continue
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for m in checker.Checker(tree, filename=str(path.relative_to(REPO))).messages:
            if isinstance(m, undefined):
                found.append(str(m))
    assert not found, "\n".join(found)
