"""File modes for outputs written through a temporary file or a library that writes 0600."""

from __future__ import annotations

import os

__all__ = ["new_file_mode"]


def new_file_mode() -> int:
    """The mode `open()` gives a new file here: 0o666 less the process umask. Reading the umask
    means setting it: to owner-only meanwhile, so that a file another thread creates in that
    instant is never more open than it should be."""
    mask = os.umask(0o077)
    os.umask(mask)
    return 0o666 & ~mask
