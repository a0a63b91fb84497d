"""Generated protobuf code for the schemas in ``protos/`` (committed; see :mod:`.regen`).

Import the modules directly (``from forgetful.proto import trajectory_pb2``). Do not edit the
``*_pb2.py`` files: change ``protos/*.proto`` and run ``python -m forgetful.proto.regen``;
``tests/test_protos.py`` fails when they are stale.
"""
