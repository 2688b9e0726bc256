"""An installable package (issue 19): from a clean checkout (the tracked files only, so no
generated module lying around), a wheel carries the protobuf module generated at build time
and the robot model, and `pip install .` gives console scripts that work from any folder.
The locks: made by uv with hashes, runtime and test tools apart, no unused extras."""

import os
import re
import subprocess
import sys
import sysconfig
import tomllib
import zipfile
from pathlib import Path

import pytest

from conftest import REPO

pytestmark = pytest.mark.slow
SCRIPTS = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]


@pytest.fixture(scope="module")
def checkout(tmp_path_factory):
    """The files git would commit (what a fresh clone has, generated files left out), copied."""
    try:
        files = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=REPO, capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError) as exc:
        pytest.skip(f"not a git checkout ({exc}): cannot tell the tracked files")
    dst = tmp_path_factory.mktemp("checkout")
    for name in files.decode().split("\0"):
        if not name or not (REPO / name).is_file():
            continue
        (dst / name).parent.mkdir(parents=True, exist_ok=True)
        (dst / name).write_bytes((REPO / name).read_bytes())
    assert not list((dst / "services").rglob("*_pb2.py"))     # generated, never committed
    return dst


def _pip(python, *args, cwd=None):
    proc = subprocess.run([python, "-m", "pip", "--disable-pip-version-check", *args], capture_output=True,
                          text=True, timeout=600, cwd=cwd)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


def test_a_wheel_carries_the_generated_module_and_the_model(checkout, tmp_path):
    # No build isolation: the build requirements come from requirements-build.lock (make setup).
    _pip(sys.executable, "wheel", "--no-deps", "--no-build-isolation", "-w", str(tmp_path), str(checkout))
    (wheel,) = tmp_path.glob("cellguard-*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        generated = z.read("cellguard/v1/messages_pb2.py").decode()
        entry_points = z.read(next(n for n in names if n.endswith(".dist-info/entry_points.txt"))).decode()
        metadata = z.read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    assert "Separation" in generated
    for proto in (REPO / "proto").rglob("*.proto"):           # every .proto has its module
        assert str(proto.relative_to(REPO / "proto").with_suffix("")) + "_pb2.py" in names, proto
    assert {"cellguard/models/irb120/irb120.urdf", "cellguard/models/irb120/collision.json"} <= names
    for script in SCRIPTS:
        assert re.search(rf"^{re.escape(script)} = ", entry_points, re.M), script
    assert "Requires-Python: <3.14,>=3.11" in metadata or "Requires-Python: >=3.11,<3.14" in metadata


@pytest.fixture(scope="module")
def installed(checkout, tmp_path_factory):
    """`pip install .` of the clean checkout into a new venv; its dependencies are this
    environment's (a .pth to its site-packages), so nothing is fetched."""
    venv = tmp_path_factory.mktemp("venv")
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    py = str(venv / "bin" / "python")
    purelib = subprocess.run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             capture_output=True, text=True, check=True).stdout.strip()
    # This environment's packages, after the new venv's own: its editable cellguard is not
    # seen (the .pth files of a folder added this way are not run).
    Path(purelib, "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    _pip(py, "install", "--no-deps", "--no-build-isolation", ".", cwd=checkout)
    return venv


def test_pip_install_gives_console_scripts_that_work_from_anywhere(installed, tmp_path):
    py = str(installed / "bin" / "python")
    where = subprocess.run([py, "-c", "import cellguard, cellguard.v1.messages_pb2 as m; print(m.__file__)"],
                           capture_output=True, text=True, cwd=tmp_path, timeout=60)
    assert where.returncode == 0, where.stderr
    assert where.stdout.strip().startswith(str(installed)), where.stdout      # the installed copy, not the repo
    for script in SCRIPTS:
        proc = subprocess.run([str(installed / "bin" / script), "--help"], capture_output=True, text=True,
                              cwd=tmp_path, timeout=120)
        assert proc.returncode == 0, (script, proc.stderr[-2000:])
        assert "usage" in proc.stdout.lower(), script
    # Real work with the packaged model: the safety report (robot model, law, figures).
    proc = subprocess.run([str(installed / "bin" / "cellguard"), "safety-report", "--out", str(tmp_path / "sr")],
                          capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (tmp_path / "sr" / "safety_report.json").exists()
    model = subprocess.run([py, "-c", "from cellguard.core.robot_model import default_urdf_path, load_robot_model; "
                            "print(default_urdf_path()); print(len(load_robot_model().primitives))"],
                           capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert model.returncode == 0, model.stderr[-2000:]
    urdf, n = model.stdout.split()
    assert urdf.startswith(str(installed)) and int(n) > 0


def _pins(lock: Path) -> dict[str, str]:
    return {m[1].lower(): m[2] for m in re.finditer(r"^([A-Za-z0-9_.-]+)==([^ ;\\]+)", lock.read_text(), re.M)}


def test_the_locks_are_made_by_a_tool_with_hashes_runtime_and_tests_apart():
    runtime, test, build = (REPO / n for n in ("requirements.lock", "requirements-test.lock",
                                                "requirements-build.lock"))
    for lock in (runtime, test, build):
        text = lock.read_text()
        assert "autogenerated by uv" in text and "make lock" in text, lock.name
        blocks = re.split(r"\n(?=[A-Za-z])", text.split("\n", 2)[2].strip())
        for block in blocks:
            if not block.startswith("#"):
                assert "--hash=sha256:" in block, (lock.name, block.splitlines()[0])
    rt, ts = _pins(runtime), _pins(test)
    for tool in ("pytest", "hypothesis", "pytest-rerunfailures", "rtree"):
        assert tool in ts and tool not in rt, tool
    for shared in set(rt) & set(ts):
        assert rt[shared] == ts[shared], shared                 # the test lock is made against the runtime one
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    for dep in project["dependencies"]:
        name, version = dep.split("==")
        assert rt[name.lower()] == version, dep
    # yourdfpy's trimesh[easy] extras, none of which cellguard uses, are not installed
    for unused in ("httpx", "shapely", "manifold3d", "pycollada", "networkx", "jsonschema", "embreex", "vhacdx"):
        assert unused not in rt, unused
    assert project["requires-python"] == ">=3.11,<3.14"


def test_setup_installs_the_locks_with_hashes():
    make = (REPO / "Makefile").read_text()
    for lock in ("requirements.lock", "requirements-test.lock", "requirements-build.lock"):
        assert re.search(rf"pip install .*--require-hashes -r {re.escape(lock)}", make), lock
