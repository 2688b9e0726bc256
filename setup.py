"""Build hook: the protobuf modules and the robot model go into every build.

``pip install .``, a wheel or an sdist built from a clean checkout carry the protobuf modules
(``cellguard/v1/messages_pb2.py``, ``cellguard/egm/egm_robot_pb2.py``: one per ``.proto``
under ``proto/``), generated here by grpc_tools' protoc (a build requirement in
pyproject.toml), and the IRB-120 model (``models/irb120``) as ``cellguard/models/irb120``. An editable install (``pip install -e .``)
writes the generated modules into the source tree instead. Everything else is in pyproject.toml.
"""

import glob
import os
import shutil

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = os.path.dirname(os.path.abspath(__file__))
PROTO_ROOT = "proto"
MODEL_FILES = ("irb120.urdf", "collision.json")


def protos() -> list[str]:
    """Every .proto under proto/ (the bus messages; the EGM messages for cellguard.runtime.egm_feedback),
    relative to proto/."""
    root = os.path.join(HERE, PROTO_ROOT)
    return sorted(os.path.relpath(p, root) for p in glob.glob(os.path.join(root, "**", "*.proto"), recursive=True))


def generated(out_dir: str) -> list[str]:
    return [os.path.join(out_dir, p[: -len(".proto")] + "_pb2.py") for p in protos()]


def generate_messages(out_dir: str) -> list[str]:
    """Run protoc on every .proto; returns the generated files' paths."""
    from grpc_tools import protoc  # a build requirement (pyproject.toml [build-system])

    os.makedirs(out_dir, exist_ok=True)
    root = os.path.join(HERE, PROTO_ROOT)
    for proto in protos():
        if protoc.main(["grpc_tools.protoc", f"-I{root}", f"--python_out={out_dir}", os.path.join(root, proto)]) != 0:
            raise RuntimeError(f"protoc failed on {PROTO_ROOT}/{proto}")
    return generated(out_dir)


class BuildPyWithGenerated(build_py):
    def run(self):
        super().run()
        # editable: into the source tree (services/), which the install points at
        target = os.path.join(HERE, "services") if self.editable_mode else self.build_lib
        generate_messages(target)
        if not self.editable_mode:
            models = os.path.join(self.build_lib, "cellguard", "models", "irb120")
            os.makedirs(models, exist_ok=True)
            for name in MODEL_FILES:
                shutil.copy2(os.path.join(HERE, "models", "irb120", name), models)

    def get_outputs(self, include_bytecode=True):
        outputs = super().get_outputs(include_bytecode)
        if not self.editable_mode:
            outputs += generated(self.build_lib)
            outputs += [os.path.join(self.build_lib, "cellguard", "models", "irb120", n) for n in MODEL_FILES]
        return outputs


setup(cmdclass={"build_py": BuildPyWithGenerated})
