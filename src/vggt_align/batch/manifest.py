"""The batch manifest: which sequences, where their chunks and ground truth are, which methods.

TOML::

    methods = ["host", "sgia-global"]          # default for every sequence
    [defaults]                                  # realign options for every sequence
    camera_height = 1.65

    [[sequence]]
    name = "07"
    chunks = "runs/07/_tmp_results_unaligned"   # paths are relative to the manifest's folder
    gt = "kitti/poses/07.txt"
    gt_cloud = "kitti/clouds/07.ply"            # optional: chamfer distance of the dense cloud
    methods = ["host", "sgia-sequential"]       # optional, per sequence
    overlap = 30                                # optional realign options (see OPTIONS)

CSV: a header row with ``name, chunks, gt`` and optionally ``gt_cloud``, ``methods``
(separated by ``;``) and any of :data:`OPTIONS`; one sequence per row.
"""

from __future__ import annotations

import csv
import os
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["METHODS", "OPTIONS", "Manifest", "ManifestError", "SequenceJob", "read_manifest"]

#: method name -> (sgia on, SGIA mode or None)
METHODS: dict[str, tuple[bool, str | None]] = {
    "host": (False, None), "sgia-global": (True, "global"), "sgia-sequential": (True, "sequential"),
    "sgia-online": (True, "online"),
}
#: realign options a manifest may set, with their types.
OPTIONS: dict[str, type] = {"host": str, "overlap": int, "camera_height": float, "align_method": str,
                            "using_sim3": bool, "seed": int}
DEFAULT_METHODS = ("host", "sgia-global")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


class ManifestError(ValueError):
    """A manifest that cannot be run; the message names the file, the sequence and the field."""


@dataclass(frozen=True)
class SequenceJob:
    """One sequence of the manifest (paths resolved against the manifest's folder).

    :param name: the sequence's name (its output folder; letters, digits, ``.``, ``_``, ``-``).
    :param chunks: VGGT-Long's chunk folder (``_tmp_results_unaligned``).
    :param gt: ground-truth poses (KITTI, VGGT-Long or TUM layout), camera-to-world.
    :param gt_cloud: optional ground-truth point cloud (PLY), for the chamfer column.
    :param methods: the methods to run (keys of :data:`METHODS`).
    :param options: realign options (keys of :data:`OPTIONS`).
    """

    name: str
    chunks: Path
    gt: Path
    gt_cloud: Path | None = None
    methods: tuple[str, ...] = DEFAULT_METHODS
    options: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Manifest:
    path: Path
    sequences: tuple[SequenceJob, ...]

    def tasks(self) -> list[tuple[SequenceJob, str]]:
        """Every (sequence, method), in manifest order."""
        return [(job, m) for job in self.sequences for m in job.methods]


def _typed(where: str, key: str, value: Any, typed: bool = False) -> Any:
    """``value`` as option ``key``'s type.  ``typed`` (TOML, whose values carry a type): the
    value must already be of it (an int is a number too), so ``overlap = "30"`` is refused
    rather than read as 30; CSV cells are text and are converted."""
    kind = OPTIONS[key]
    if typed:
        ok = (isinstance(value, kind) and not (kind is not bool and isinstance(value, bool))) or \
            (kind is float and isinstance(value, int) and not isinstance(value, bool))
        if not ok:
            noun = {bool: "true or false", int: "an integer", float: "a number", str: "text"}[kind]
            raise ManifestError(f"{where}: {key} must be {noun}, got {value!r} ({type(value).__name__}"
                                f"{'; write it without quotes' if isinstance(value, str) else ''})")
        return float(value) if kind is float else value
    if kind is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.strip().lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.strip().lower() in ("true", "1", "yes")
        raise ManifestError(f"{where}: {key} must be true or false, got {value!r}")
    try:
        v = kind(value)
    except (TypeError, ValueError):
        raise ManifestError(f"{where}: {key} must be {'an integer' if kind is int else 'a number' if kind is float else 'text'}, "
                            f"got {value!r}") from None
    return v


def _job(where: str, row: dict, base: Path, methods: tuple[str, ...], defaults: dict,
         typed: bool = False) -> SequenceJob:
    for key in ("name", "chunks", "gt"):
        if not str(row.get(key) or "").strip():
            raise ManifestError(f"{where}: missing '{key}'")
    name = str(row["name"]).strip()
    if not _NAME.match(name):
        raise ManifestError(f"{where}: name {name!r} must be letters, digits, '.', '_' or '-' (it names a folder)")
    raw = row.get("methods")
    if raw is not None and raw != "":
        methods = tuple(m.strip() for m in (raw.split(";") if isinstance(raw, str) else raw) if str(m).strip())
    unknown = [m for m in methods if m not in METHODS]
    if unknown or not methods:
        raise ManifestError(f"{where}: unknown method {unknown[0] if unknown else '(none)'!r}; known: "
                            f"{', '.join(METHODS)}")
    known = {"name", "chunks", "gt", "gt_cloud", "methods", *OPTIONS}
    extra = sorted(k for k, v in row.items() if k not in known and v not in (None, ""))
    if extra:
        raise ManifestError(f"{where}: unknown field {extra[0]!r}; known: {', '.join(sorted(known))}")
    options = dict(defaults)
    for key in OPTIONS:
        if row.get(key) not in (None, ""):
            options[key] = _typed(where, key, row[key], typed)
    cloud = row.get("gt_cloud")
    return SequenceJob(name=name, chunks=(base / str(row["chunks"])).resolve(), gt=(base / str(row["gt"])).resolve(),
                       gt_cloud=(base / str(cloud)).resolve() if cloud not in (None, "") else None,
                       methods=methods, options=options)


def _toml(path: Path) -> dict:
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover - Python 3.10
        try:
            import tomli as tomllib
        except ImportError:
            raise ManifestError(f"{path}: TOML manifests need Python 3.11 or the 'tomli' package (pip install "
                                f"'.[batch]' from a checkout of this repository); or write the manifest as "
                                f"CSV") from None
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ManifestError(f"{path}: not valid TOML ({exc})") from None


def read_manifest(path: str | os.PathLike) -> Manifest:
    """Read and check a TOML (``.toml``) or CSV (``.csv``) manifest.

    :raises ManifestError: an unreadable file, a missing or unknown field, a bad value, an
        unknown method, two sequences of one name (the message names where).
    """
    path = Path(path)
    if not path.is_file():
        raise ManifestError(f"manifest not found: {path}")
    base = path.resolve().parent
    if path.suffix.lower() == ".toml":
        data = _toml(path)
        methods = tuple(data.get("methods", DEFAULT_METHODS))
        defaults_raw = data.get("defaults", {})
        if not isinstance(defaults_raw, dict):
            raise ManifestError(f"{path}: [defaults] must be a table")
        defaults = {}
        for k, v in defaults_raw.items():
            if k not in OPTIONS:
                raise ManifestError(f"{path}: [defaults]: unknown option {k!r}; known: {', '.join(OPTIONS)}")
            defaults[k] = _typed(f"{path}: [defaults]", k, v, typed=True)
        rows = data.get("sequence", [])
        if not isinstance(rows, list):
            raise ManifestError(f"{path}: 'sequence' must be an array of tables ([[sequence]])")
        jobs = [_job(f"{path}: sequence {i + 1}", dict(r), base, methods, defaults, typed=True)
                for i, r in enumerate(rows)]
    elif path.suffix.lower() == ".csv":
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            if reader.fieldnames is None or not {"name", "chunks", "gt"} <= {h.strip() for h in reader.fieldnames}:
                raise ManifestError(f"{path}: the header must name the columns name, chunks, gt (got "
                                    f"{reader.fieldnames})")
            jobs = [_job(f"{path}: line {i + 2}", {k.strip(): (v.strip() if isinstance(v, str) else v)
                                                   for k, v in r.items() if k}, base, DEFAULT_METHODS, {})
                    for i, r in enumerate(reader)]
    else:
        raise ManifestError(f"{path}: a manifest is a .toml or a .csv file")
    if not jobs:
        raise ManifestError(f"{path}: no sequence")
    seen: set[str] = set()
    for job in jobs:
        if job.name in seen:
            raise ManifestError(f"{path}: two sequences named {job.name!r} (names are output folders)")
        seen.add(job.name)
    return Manifest(path=path, sequences=tuple(jobs))
