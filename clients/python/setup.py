"""Builds the gRPC stubs of the rovlab service into the package (`rovlab.v1.rovlab_pb2`,
`rovlab.v1.rovlab_pb2_grpc`) from the repository's proto/ at install time, so the stubs are always
the server's current API and match the installed protobuf/grpcio (never committed, never stale).

The proto is looked up at ../../proto (a checkout: `pip install ./clients/python`) or at
$ROVLAB_PROTO_DIR.
"""

import os
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = Path(__file__).resolve().parent


def proto_dir() -> Path:
    explicit = os.environ.get("ROVLAB_PROTO_DIR")
    candidates = [Path(explicit)] if explicit else []
    candidates.append(HERE.parent.parent / "proto")
    for candidate in candidates:
        if (candidate / "rovlab" / "v1" / "rovlab.proto").is_file():
            return candidate
    raise SystemExit(
        "rovlab: proto/rovlab/v1/rovlab.proto not found; install from a checkout "
        "(pip install ./clients/python) or set ROVLAB_PROTO_DIR"
    )


class BuildWithStubs(build_py):
    def run(self):
        super().run()
        from grpc_tools import protoc

        out = Path(self.build_lib)
        protos = proto_dir()
        code = protoc.main([
            "grpc_tools.protoc",
            f"-I{protos}",
            f"--python_out={out}",
            f"--pyi_out={out}",
            f"--grpc_python_out={out}",
            str(protos / "rovlab" / "v1" / "rovlab.proto"),
        ])
        if code != 0:
            raise SystemExit("rovlab: protoc failed")
        (out / "rovlab" / "v1" / "__init__.py").write_text('"""Generated gRPC stubs of rovlab.v1."""\n')


setup(cmdclass={"build_py": BuildWithStubs})
