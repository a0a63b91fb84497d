"""Regenerate the committed ``*_pb2.py`` modules from ``protos/*.proto`` with grpc_tools' protoc.

Usage: ``python -m forgetful.proto.regen`` (writes next to this file), or
``regenerate(out_dir)`` to write elsewhere (the staleness test compares such a copy).
"""

from __future__ import annotations

import sys
from pathlib import Path

from ..errors import ForgetfulError

#: The .proto files that have generated modules here; each is self-contained (no imports), so the
#: generated modules need no import-path rewriting inside the package.
PROTO_FILES = ("trajectory.proto", "weights.proto")

HERE = Path(__file__).resolve().parent


def proto_dir() -> Path:
    """The repository's ``protos/`` folder (present in a source checkout, not in a wheel)."""
    d = HERE.parents[2] / "protos"
    if not d.is_dir():
        raise ForgetfulError(f"protos folder not found at {d}: regenerate from a source checkout")
    return d


def regenerate(out_dir: Path | str | None = None) -> list[Path]:
    """Run protoc on every file of :data:`PROTO_FILES` into ``out_dir`` (default: this package).

    Returns the generated files. Raises ForgetfulError when protoc fails (its message included).
    """
    try:
        from grpc_tools import protoc
    except ImportError as e:  # pragma: no cover - dev dependency
        raise ForgetfulError("grpcio-tools is needed to regenerate: pip install grpcio-tools") from e
    out = Path(out_dir) if out_dir is not None else HERE
    out.mkdir(parents=True, exist_ok=True)
    src = proto_dir()
    args = ["grpc_tools.protoc", f"--proto_path={src}", f"--python_out={out}", *(str(src / f) for f in PROTO_FILES)]
    rc = protoc.main(args)
    if rc != 0:
        raise ForgetfulError(f"protoc failed with exit code {rc} on {', '.join(PROTO_FILES)}")
    return [out / f.replace(".proto", "_pb2.py") for f in PROTO_FILES]


if __name__ == "__main__":
    for p in regenerate(sys.argv[1] if len(sys.argv) > 1 else None):
        print(p)
