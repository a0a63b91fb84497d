"""The committed generated protobuf code is current, and the schemas follow the house rules."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from forgetful.proto import regen

ROOT = Path(__file__).resolve().parents[1]


def test_generated_code_is_current(tmp_path):
    """Regenerate with grpc_tools' protoc into a temp dir: the committed files must be identical."""
    pytest.importorskip("grpc_tools")
    fresh = regen.regenerate(tmp_path)
    for f in fresh:
        committed = regen.HERE / f.name
        assert committed.exists(), f"{committed} is missing: run python -m forgetful.proto.regen"
        assert committed.read_bytes() == f.read_bytes(), (
            f"{committed.name} is stale: run python -m forgetful.proto.regen and commit the result")


def test_every_proto_file_has_generated_code():
    on_disk = sorted(p.name for p in (ROOT / "protos").glob("*.proto"))
    assert on_disk == sorted(regen.PROTO_FILES)


@pytest.mark.parametrize("name", regen.PROTO_FILES)
def test_every_field_commented_and_next_free_noted(name):
    """Each field has a comment on the line above, and each message notes its next free field id."""
    lines = (ROOT / "protos" / name).read_text().splitlines()
    field = re.compile(r"^\s*(repeated\s+|optional\s+)?(map<[^>]+>|[\w.]+)\s+\w+\s*=\s*(\d+)\s*;")
    stack: list[list[int]] = []
    for i, line in enumerate(lines):
        s = line.strip()
        if s.startswith("message "):
            assert lines[i - 1].strip().startswith("//"), f"{name}:{i + 1}: message without a comment"
            stack.append([])
            continue
        m = field.match(line)
        if m and stack:
            assert lines[i - 1].strip().startswith("//"), f"{name}:{i + 1}: field without a comment: {s}"
            stack[-1].append(int(m.group(3)))
        nf = re.match(r"^//\s*next free field:\s*(\d+)", s)
        if nf:
            assert stack, f"{name}:{i + 1}: next-free note outside a message"
            ids = stack[-1]
            assert int(nf.group(1)) == max(ids) + 1, f"{name}:{i + 1}: next free field should be {max(ids) + 1}"
            stack[-1] = [-1]  # mark as noted
        if s == "}" and stack:
            assert stack.pop() == [-1], f"{name}:{i + 1}: message without a 'next free field' note"


def test_messages_round_trip():
    from forgetful.proto import weights_pb2

    w = weights_pb2.WeightsManifest(run_id="r", version=3, estimator="lstm", format="safetensors",
                                    tensors=[weights_pb2.TensorInfo(name="w", dtype="F32", shape=[2, 3])])
    assert weights_pb2.WeightsManifest.FromString(w.SerializeToString()) == w
