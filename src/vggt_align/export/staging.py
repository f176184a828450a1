"""An output folder written whole or not at all: everything goes to a hidden temp folder beside
it, which is renamed into place at the end (the folder-sized counterpart of
:mod:`chunk_adapters.io.atomic`).  A failed or interrupted export leaves no partial folder,
and an existing output is only replaced with ``force``.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Sequence

__all__ = ["check_output", "staged_folder"]


def _inside(a: Path, b: Path) -> bool:
    """Whether ``a`` is ``b`` or lies inside it."""
    try:
        a.resolve().relative_to(b.resolve())
        return True
    except ValueError:
        return False


def check_output(out: Path, force: bool, inputs: Sequence[Path] = (), read_only: Sequence[Path] = ()) -> None:
    """Refuse an output folder that exists (without ``force``), is a file, is or holds one of the
    ``inputs``, or lies inside a ``read_only`` folder (the chunk cache).

    :raises ValueError: naming the folder and what to do.
    """
    out = Path(out)
    for p in inputs:
        if _inside(Path(p), out):
            raise ValueError(f"--out {out} is (or holds) the input {p}: choose another output folder")
    for p in read_only:
        if _inside(out, Path(p)):
            raise ValueError(f"--out {out} lies inside {p}, which is only ever read: choose another output folder")
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a folder")
    if out.exists() and not force:
        raise ValueError(f"--out {out} already exists (an earlier export?): pass --force to replace it")


@contextmanager
def staged_folder(out: Path, force: bool = False) -> Iterator[Path]:
    """Yield a fresh temp folder beside ``out``; on a clean exit it becomes ``out`` (an existing
    ``out`` is replaced when ``force``), on any exception it is removed."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_umask())
        if out.exists():
            if not force:
                raise ValueError(f"--out {out} appeared during the export: pass --force to replace it")
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
            os.replace(out, old / out.name)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask
