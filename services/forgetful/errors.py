"""The one error type the command line turns into a one-line message (no traceback)."""


class ForgetfulError(Exception):
    """Bad input or an unusable resource; the message names the bad value and, where it helps, the fix."""
