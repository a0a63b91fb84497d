"""Errors of the trajectory store. All are ForgetfulErrors, so the CLI prints them as one line."""

from __future__ import annotations

from ..errors import ForgetfulError


class StoreError(ForgetfulError):
    """The store cannot do what was asked: unreachable or unsuitable server, bad request, full memory."""


class SchemaError(StoreError):
    """A trajectory (or a schema) does not match the run's declared schema; nothing was stored."""


class CorruptEntry(StoreError):
    """A stored value does not decode to a valid trajectory of the run (readers skip and count it)."""
