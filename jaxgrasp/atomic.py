"""Files written whole or not at all: each is written to ``<path>.tmp`` and renamed into place
(``os.replace``, atomic on one file system), so an interrupted run never leaves one half
written and a reader never sees one half read.
"""

from __future__ import annotations

import os

import numpy as np

__all__ = ["write_npz", "write_text"]


def write_text(path: str | os.PathLike, text: str) -> str:
    """Write ``text`` to ``path`` atomically (line ends as given); returns ``path``."""
    path = os.fspath(path)
    with open(path + ".tmp", "w", newline="") as f:
        f.write(text)
    os.replace(path + ".tmp", path)
    return path


def write_npz(path: str | os.PathLike, **arrays) -> str:
    """Write ``arrays`` to ``path`` as an uncompressed ``.npz`` atomically; returns ``path``."""
    path = os.fspath(path)
    with open(path + ".tmp", "wb") as f:
        np.savez(f, **{name: np.asarray(value) for name, value in arrays.items()})
    os.replace(path + ".tmp", path)
    return path
