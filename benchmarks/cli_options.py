"""The options every benchmark shares: ``--quick`` (the same code path on tiny inputs, what CI
runs) and ``--out`` (the folder for its JSON and markdown), and the atomic writes there.

A quick run never writes into ``benchmarks/results/``, which holds the committed full runs.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any, Mapping, Sequence

from chunk_adapters.io.atomic import atomic_write_text

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
QUICK_OUT = HERE.parent / "out" / "benchmarks-quick"

__all__ = ["RESULTS", "QUICK_OUT", "add_run_options", "output_dir", "parse_run_args", "write_json", "write_text"]


def add_run_options(ap: argparse.ArgumentParser, quick_help: str) -> None:
    """Add ``--quick`` (described by ``quick_help``) and ``--out DIR`` to ``ap``."""
    ap.add_argument("--quick", action="store_true", help=quick_help)
    ap.add_argument("--out", type=Path, default=None,
                    help=f"folder for the JSON/markdown (default: benchmarks/results; with --quick: {QUICK_OUT})")


def output_dir(ap: argparse.ArgumentParser, args: argparse.Namespace, quick: bool | None = None,
               flag: str = "--quick") -> Path:
    """The folder ``args.out`` names, or the mode's default; a quick run that points at
    ``benchmarks/results/`` is refused through ``ap.error`` (exit status 2).

    :param quick: whether this is a reduced run (default ``args.quick``), named ``flag`` in the error.
    """
    quick = bool(args.quick) if quick is None else quick
    out = Path(args.out) if args.out is not None else (QUICK_OUT if quick else RESULTS)
    if quick and _inside(out, RESULTS):
        ap.error(f"--out {out}: a {flag} run never writes into {RESULTS} (it holds the committed full runs)")
    if out.exists() and not out.is_dir():
        ap.error(f"--out {out} exists and is not a folder")
    return out


def parse_run_args(ap: argparse.ArgumentParser, argv: Sequence[str] | None, quick: Mapping[str, Any],
                   quick_help: str | None = None) -> tuple[argparse.Namespace, Path]:
    """Add ``--quick`` and ``--out`` to ``ap``, parse ``argv``, and with ``--quick`` set every
    ``quick`` entry on the namespace (argument name -> its quick value).

    :return: (the arguments, the output folder of :func:`output_dir`).
    """
    add_run_options(ap, quick_help or "seconds: " + ", ".join(f"{k}={v}" for k, v in quick.items()))
    args = ap.parse_args(argv)
    out = output_dir(ap, args)
    if args.quick:
        for key, value in quick.items():
            setattr(args, key, value)
    return args, out


def _inside(path: Path, folder: Path) -> bool:
    p, f = path.resolve(), folder.resolve()
    return p == f or f in p.parents


def write_text(folder: Path, name: str, text: str) -> Path:
    """``folder/name`` written atomically (the folder is created)."""
    Path(folder).mkdir(parents=True, exist_ok=True)
    return atomic_write_text(Path(folder) / name, text)


def write_json(folder: Path, name: str, obj: Any, **dumps: Any) -> Path:
    """``obj`` as ``folder/name``, atomically; ``dumps`` go to :func:`json.dumps` (default indent 2)."""
    dumps.setdefault("indent", 2)
    return write_text(folder, name, json.dumps(obj, **dumps))
