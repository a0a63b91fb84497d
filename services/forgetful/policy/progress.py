"""The progress bar of the policy trainers (quiet when stderr is not a terminal)."""

from __future__ import annotations

import sys


def progress_bar(total: int, enabled: bool, desc: str):
    from tqdm.auto import tqdm

    tty = sys.stderr.isatty()
    return tqdm(total=total, desc=desc, disable=not enabled, unit="step", dynamic_ncols=True,
                mininterval=0.5 if tty else 30.0)
