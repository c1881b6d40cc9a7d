"""Atomic file output shared by every writer: a temporary file beside the target, renamed into place only
when it is complete, so an error never leaves a half-written file."""
from __future__ import annotations

import os
import tempfile
import zipfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np


def default_file_mode() -> int:
    """The mode a new file gets from ``open()`` under the current umask (``0o644`` for umask 022)."""
    um = os.umask(0)
    os.umask(um)
    return 0o666 & ~um


@contextmanager
def atomic_output(path, suffix: str | None = None):
    """``with atomic_output("out.glb") as tmp: write(tmp)`` — ``tmp`` (a str path in the same folder, ending in
    ``suffix`` or the target's own suffix so format-sniffing writers work) replaces ``path`` on success and is
    removed on any error."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise ValueError(f"{path}: folder {folder} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".tmp" + (path.suffix if suffix is None else suffix),
                               dir=folder)
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, default_file_mode())  # mkstemp makes 0600 files
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_savez(path, data: dict) -> None:
    """Write ``data`` as a .npz atomically (:func:`atomic_output`) with :func:`savez_fast`."""
    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"{path}: expected a .npz file name")
    with atomic_output(path) as tmp:
        savez_fast(tmp, data)


def savez_fast(path, data: dict, level: int = 1) -> None:
    """``np.savez_compressed`` at zlib level 1: a readable .npz, 3-4x faster to write than level 6, ~10% larger.
    Large float64 arrays (coordinates: they hardly compress) are stored as they are, 4x faster again."""
    from numpy.lib import format as npformat

    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=level) as zf:
        for name, value in data.items():
            a = np.asanyarray(value)
            entry = f"{name}.npy"
            if a.dtype == np.float64 and a.size >= 4096:
                entry = zipfile.ZipInfo(entry)
                entry.compress_type = zipfile.ZIP_STORED
            with zf.open(entry, "w", force_zip64=True) as fh:
                npformat.write_array(fh, a, allow_pickle=False)
