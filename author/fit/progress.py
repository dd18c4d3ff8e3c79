"""The studies' progress bars: tqdm on stderr, gone when done, off when not wanted."""

from __future__ import annotations

import sys


def progress_bar(total: int, desc: str, enabled: bool):
    """A tqdm bar of `total` steps named `desc`; `enabled` False: a bar that shows nothing."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, file=sys.stderr, leave=False, disable=not enabled)
