"""Hostile and damaged chunk files: nothing a cache carries runs, and no damage gets past a
one-line refusal or a run with finite poses.

The payloads (:data:`hostile_files.PAYLOADS`: ``os.system``, ``posix.system``,
``builtins.exec`` / ``eval`` / ``getattr`` / ``__import__``, ``subprocess.Popen``,
``functools.partial``, ``operator.attrgetter``, and numpy names that reach the file system:
``numpy.load``, ``numpy.lib.format.open_memmap``, the dotted ``numpy.ndarray.tofile``) each
create a marker file when they run.  Each is put in a VGGT-Long chunk dict, a DA3-Streaming
``Prediction`` and a VGGT-Long loop chunk; an unpickler without an allow-list runs every one
of them (the marker appears), and every reader of this package refuses every one, naming the
file and the global, with no marker and the cache byte for byte as it was: in memory, streamed,
through ``vggt-align realign`` on a copy of the shared KITTI 04 chunks, and through
``vggt-align batch``.  Then a seeded fuzz of truncations and byte flips of a chunk file.
"""

from __future__ import annotations

import base64
import os
import pickletools
import shutil
import signal
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from chunk_adapters.align.da3 import load_da3_chunk_dict
from chunk_adapters.align.loop_closure import write_loop_closures
from chunk_adapters.io import chunk_run
from chunk_adapters.io.chunk_io import ChunkFileError, load_chunk_file
from chunk_adapters.io.chunk_run import scan_chunk_run
from chunk_adapters.io.da3_cache import Da3Aux, load_da3_chunk_file
from chunk_adapters.io.npy_index import index_chunk_file
from chunk_adapters.io.pose_io import read_poses
from chunk_adapters.io.safe_pickle import (CONTAINER_GLOBALS, NUMPY_GLOBALS, STAND_IN_NAMES, RefusedGlobalError,
                                           allowed_globals)
from chunk_adapters.reference_hosts.vggt_long import VGGT_Long, default_config
from chunk_adapters.sim.model import SimConfig, SimulatedModel, load_trajectory
from hostile_files import PAYLOADS, Global, folder_hashes, npy_bytes, payload, run_unsafely
from vggt_align import realign as realign_module
from vggt_align.cli import main
from vggt_align.realign import realign

NAMES = list(PAYLOADS)
HOSTS = ("vggt-long", "da3-streaming")
SIM = ["--max-frames", "16", "--chunk-size", "8", "--overlap", "4", "--height", "6", "--width", "10",
       "--no-gt-cloud"]
SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "host_reference" / "vggt_long_kitti04" / "chunks"
HOST_PICKLES = Path(__file__).parent / "data" / "host_pickles"
STREAM = 1             # max_cache_bytes: every folder is above it, so the run is streamed


@pytest.fixture(scope="module")
def caches(tmp_path_factory) -> dict[str, Path]:
    """A tiny simulated cache (3 chunks of 8 frames, 6x10 pixels) per host layout."""
    root = tmp_path_factory.mktemp("caches")
    out = {}
    for host, fmt in zip(HOSTS, ("vggt", "da3")):
        assert main(["-q", "simulate", "--out", str(root / host), "--format", fmt, *SIM]) == 0
        out[host] = root / host
    return out


def _hostile_file(src: Path, host: str, name: str, marker: Path) -> bytes:
    """``src`` (a chunk file of ``host``'s layout) with payload ``name`` added to what it holds."""
    if host == "da3-streaming":
        pred = load_da3_chunk_file(src)
        pred.aux = {**(pred.aux or {}), "evil": payload(name, marker)}
        return npy_bytes(pred)
    d = load_chunk_file(src)
    d["evil"] = payload(name, marker)
    return npy_bytes(d)


def _hostile_copy(src: Path, dst: Path, host: str, name: str, marker: Path, index: int = 1) -> Path:
    """A copy of the cache ``src`` whose ``chunk_{index}.npy`` carries payload ``name``."""
    shutil.copytree(src, dst)
    (dst / f"chunk_{index}.npy").write_bytes(_hostile_file(src / f"chunk_{index}.npy", host, name, marker))
    return dst


def _refused(exc: BaseException, path: Path, name: str) -> None:
    """``exc`` refuses ``path`` naming the global ``name``, on one line."""
    msg = str(exc)
    assert isinstance(exc, RefusedGlobalError), msg
    assert f"{exc.module}.{exc.name}" == name and exc.path == path
    assert msg.startswith(f"chunk file {path} names {name}, which is not on the allow-list") and "\n" not in msg


def _host_pickle(fixture: str, folder: Path) -> Path:
    """``tests/data/host_pickles/<fixture>.npy`` (stored as base64 text) written to ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{fixture}.npy"
    path.write_bytes(base64.b64decode((HOST_PICKLES / f"{fixture}.npy.b64").read_text()))
    return path


# --------------------------------------------------------------------------- the allow-list
def test_allow_list_is_the_exact_names_the_hosts_write():
    """Exactly numpy's array/dtype/scalar rebuilders (numpy 1 and 2 spellings), set and
    frozenset, and, for DA3's reader only, its three classes; nothing can be added."""
    assert set(NUMPY_GLOBALS) == {("numpy._core.multiarray", "_reconstruct"), ("numpy.core.multiarray", "_reconstruct"),
                                  ("numpy._core.multiarray", "scalar"), ("numpy.core.multiarray", "scalar"),
                                  ("numpy", "ndarray"), ("numpy", "dtype")}
    assert NUMPY_GLOBALS[("numpy", "ndarray")] is np.ndarray and NUMPY_GLOBALS[("numpy", "dtype")] is np.dtype
    assert set(CONTAINER_GLOBALS) == {("builtins", "set"), ("builtins", "frozenset")}
    assert set(allowed_globals()) == set(NUMPY_GLOBALS) | set(CONTAINER_GLOBALS)
    assert STAND_IN_NAMES == {("depth_anything_3.specs", "Prediction"), ("depth_anything_3.specs", "Gaussians"),
                              ("addict.addict", "Dict")}
    with pytest.raises(ValueError, match="stand-ins are for DA3's classes only"):
        allowed_globals({("os", "system"): object})


def _raw_npy(pickle_bytes: bytes) -> bytes:
    """An ``.npy`` header for a 0-d object array, then ``pickle_bytes`` as given."""
    head = npy_bytes(None)
    return head[: head.index(b"\n") + 1] + pickle_bytes


def test_hostile_odd_global_names_are_shown_on_one_line(tmp_path):
    """A name with a newline, or 5000 characters long (protocol 4 allows both): quoted, cut, one line."""
    path = tmp_path / "chunk_0.npy"
    module = "os\nsystem"
    name = "x" * 5000
    path.write_bytes(_raw_npy(b"\x80\x04\x8c" + bytes([len(module)]) + module.encode() + b"\x8d"
                              + len(name).to_bytes(8, "little") + name.encode() + b"\x93."))
    with pytest.raises(RefusedGlobalError) as e:
        load_chunk_file(path)
    msg = str(e.value)
    assert "\n" not in msg and len(msg) < 400 and f"names {ascii(module + '.')[:-1]}" in msg
    assert e.value.module == module and e.value.name == name


def test_hostile_dtype_state_is_refused(tmp_path):
    """A float32 dtype whose pickled flags say it holds references (numpy takes pickled flags
    as they are): refused, where an unpickler without the check builds it."""
    class BadDtype:
        def __reduce__(self):
            return Global("numpy", "dtype"), ("f4", False, True), (3, "<", None, None, None, -1, -1, 1)

    path = tmp_path / "chunk_0.npy"
    path.write_bytes(npy_bytes({"world_points": np.zeros((1, 2, 2, 3), np.float32), "d": BadDtype()}))
    assert np.load(path, allow_pickle=True).item()["d"].flags == 1      # numpy builds it as the file says
    with pytest.raises(ChunkFileError, match="the state of dtype float32 is not a plain dtype's"):
        load_chunk_file(path)


@pytest.mark.parametrize("fixture", ["vggt_long_chunk_numpy1", "vggt_long_chunk_numpy2", "da3_prediction_numpy1",
                                     "da3_prediction_numpy2"])
def test_real_host_pickles_are_read(fixture, tmp_path):
    """Files the hosts' own code wrote (tests/data/host_pickles/README.md): numpy 1.26's
    protocol-3 pickles (``numpy.core.multiarray``) and numpy 2's, a VGGT-Long dict and the real
    ``depth_anything_3.specs.Prediction`` with its ``addict.Dict`` aux."""
    path = _host_pickle(fixture, tmp_path)
    version = "numpy.core.multiarray" if fixture.endswith("1") else "numpy._core.multiarray"
    with open(path, "rb") as f:
        np.lib.format.read_magic(f)
        np.lib.format.read_array_header_1_0(f)
        strings = {word for _, arg, _ in pickletools.genops(f.read()) if isinstance(arg, str)
                   for word in arg.split(" ")}             # the argument of GLOBAL is "module name"
    assert version in strings                                  # the file really is that numpy's
    n = 2 * 3 * 4
    if fixture.startswith("vggt"):
        d = load_chunk_file(path)
        assert np.array_equal(d["world_points"], np.arange(n * 3, dtype=np.float32).reshape(2, 3, 4, 3) / 10 + 1)
        assert d["extrinsic"].dtype == np.float32 and d["extrinsic"][1, 0, 3] == 0.5 and d["mask"] is None
        return
    assert {"addict.addict", "Dict", "depth_anything_3.specs", "Prediction"} <= strings
    pred = load_da3_chunk_file(path)
    assert type(pred.aux) is Da3Aux and pred.aux == {} and pred.gaussians is None and pred.is_metric == 0
    assert np.array_equal(pred.conf, np.linspace(1, 3, n, dtype=np.float32).reshape(2, 3, 4) - 1.0)
    assert pred.extrinsics.shape == (2, 3, 4) and pred.processed_images.dtype == np.uint8


# --------------------------------------------------------------------------- the payloads are live
@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("host", HOSTS)
def test_hostile_payload_runs_without_an_allow_list(caches, tmp_path, host, name):
    """The control: read without an allow-list, each hostile file runs its payload."""
    marker = tmp_path / "marker"
    path = tmp_path / "chunk_1.npy"
    path.write_bytes(_hostile_file(caches[host] / "chunk_1.npy", host, name, marker))
    assert run_unsafely(path, marker)


def test_hostile_vggt_long_file_runs_under_np_load_allow_pickle(caches, tmp_path):
    """``np.load(allow_pickle=True)`` (the former reader, and the host's own) runs it too."""
    marker = tmp_path / "marker"
    path = tmp_path / "chunk_1.npy"
    path.write_bytes(_hostile_file(caches["vggt-long"] / "chunk_1.npy", "vggt-long", "builtins.exec", marker))
    np.load(path, allow_pickle=True)
    assert marker.exists()


# --------------------------------------------------------------------------- refused, nothing ran
@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("host", HOSTS)
def test_hostile_cache_is_refused_in_memory_and_streamed(caches, tmp_path, host, name):
    marker = tmp_path / "marker"
    folder = _hostile_copy(caches[host], tmp_path / "cache", host, name, marker)
    before = folder_hashes(folder)
    bad = folder / "chunk_1.npy"
    loader = load_da3_chunk_file if host == "da3-streaming" else load_chunk_file
    scan_loader = load_da3_chunk_dict if host == "da3-streaming" else None
    with pytest.raises(RefusedGlobalError) as e:
        loader(bad)
    _refused(e.value, bad, name)
    if host == "vggt-long":
        with pytest.raises(RefusedGlobalError) as e:
            index_chunk_file(bad)                      # the streamed reader's own walk
        _refused(e.value, bad, name)
    for budget in (chunk_run.DEFAULT_CACHE_BYTES, STREAM):
        with pytest.raises(RefusedGlobalError) as e:
            scan_chunk_run(folder, max_cache_bytes=budget, loader=scan_loader)
        _refused(e.value, bad, name)
    assert not marker.exists() and folder_hashes(folder) == before


@pytest.fixture(scope="module")
def loop_run(tmp_path_factory) -> Path:
    """A tiny VGGT-Long run with loop closure (in-tree loop): 3 chunks and one cached loop chunk."""
    root = tmp_path_factory.mktemp("loops")
    model = SimulatedModel(load_trajectory(None, max_frames=16), SimConfig(height=6, width=10))
    cfg = default_config(8, 4, loop_enable=True, loop_chunk_size=4)
    cfg["Loop"] = {"loop_list": [(13, 2)]}
    VGGT_Long(None, root, cfg, model=model, img_list=model.image_paths()).run()
    write_loop_closures(root / "loop_closures.txt", [(13, 2)])
    assert len(list((root / "_tmp_results_loop").glob("loop_*.npy"))) == 1
    return root


@pytest.mark.parametrize("name", NAMES)
def test_hostile_loop_chunk_is_refused_in_memory_and_streamed(loop_run, tmp_path, name):
    marker = tmp_path / "marker"
    run = tmp_path / "run"
    shutil.copytree(loop_run / "_tmp_results_unaligned", run / "_tmp_results_unaligned")
    shutil.copytree(loop_run / "_tmp_results_loop", run / "_tmp_results_loop")
    (bad,) = (run / "_tmp_results_loop").glob("loop_*.npy")
    bad.write_bytes(_hostile_file(bad, "vggt-long", name, marker))
    assert not marker.exists()
    before = folder_hashes(run)
    with pytest.raises(RefusedGlobalError) as e:
        load_chunk_file(bad)
    _refused(e.value, bad, name)
    for budget in (chunk_run.DEFAULT_CACHE_BYTES, STREAM):
        out = tmp_path / f"out_{budget}"
        with pytest.raises(RefusedGlobalError) as e:
            realign(run / "_tmp_results_unaligned", out, pcd=False, max_cache_bytes=budget,
                    host_options={"loops": str(loop_run / "loop_closures.txt")})
        _refused(e.value, bad, name)
        assert not out.exists()                       # no output folder left behind
    assert not marker.exists() and folder_hashes(run) == before


def test_the_loop_run_closes_its_loop_when_clean(loop_run, tmp_path):
    """The loop fixture is a working loop cache: realign reads its loop chunk and closes the loop."""
    res = realign(loop_run / "_tmp_results_unaligned", tmp_path / "o", pcd=False,
                  host_options={"loops": str(loop_run / "loop_closures.txt")})
    assert len(res.loops) == 1 and np.isfinite(res.poses).all() and res.poses.shape == (16, 4, 4)


# --------------------------------------------------------------------------- the CLI on the shared chunks
@pytest.fixture(scope="module")
def shared_copy(tmp_path_factory) -> Path:
    if not SHARED.is_dir():
        pytest.skip(f"no shared host reference chunks at {SHARED}")
    dst = tmp_path_factory.mktemp("shared") / "chunks"
    shutil.copytree(SHARED, dst)
    return dst


@pytest.mark.parametrize("streamed", [False, True], ids=["in-memory", "streamed"])
@pytest.mark.parametrize("name", NAMES)
def test_hostile_copy_of_the_shared_chunks_through_the_cli(shared_copy, tmp_path, capsys, monkeypatch, name,
                                                           streamed):
    """``vggt-align realign COPY --out O --no-sgia`` on the KITTI 04 reference chunks with a
    payload in ``chunk_1.npy``: exit 2, one line naming the file and the global, no marker,
    no output folder, the copy byte-identical.  Streamed: the budget lowered below the folder's
    size, so the scan indexes each file (:func:`index_chunk_file`) instead of loading it."""
    marker = tmp_path / "marker"
    folder = tmp_path / "chunks"
    folder.mkdir()
    for p in shared_copy.iterdir():
        (folder / p.name).hardlink_to(p)
    bad = folder / "chunk_1.npy"
    bad.unlink()
    bad.write_bytes(_hostile_file(shared_copy / "chunk_1.npy", "vggt-long", name, marker))
    before = folder_hashes(folder)
    indexed = []
    if streamed:
        def streaming_scan(*args, **kw):
            return scan_chunk_run(*args, **{**kw, "max_cache_bytes": STREAM})

        def counted_index(path):
            indexed.append(Path(path).name)
            return index_chunk_file(path)

        monkeypatch.setattr(realign_module, "scan_chunk_run", streaming_scan)
        monkeypatch.setattr(chunk_run, "index_chunk_file", counted_index)
    out = tmp_path / "out"
    assert main(["realign", str(folder), "--out", str(out), "--no-sgia"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"vggt-align realign: error: chunk file {bad} names {name}, which is not on the allow-list of a "
                   f"chunk cache (numpy arrays, dtypes and scalars, plain containers, None, DA3's Prediction): "
                   f"refused before anything in the file ran")
    assert indexed == (["chunk_0.npy", "chunk_1.npy"] if streamed else [])
    assert not marker.exists() and not out.exists() and folder_hashes(folder) == before


def test_clean_copy_of_the_shared_chunks_still_runs_streamed_and_in_memory(shared_copy, tmp_path):
    """The same copy without the payload: both reads give the same poses (the readers still work)."""
    a = realign(shared_copy, tmp_path / "a", pcd=False)
    b = realign(shared_copy, tmp_path / "b", pcd=False, max_cache_bytes=STREAM)
    assert a.poses.shape == (271, 4, 4) and np.array_equal(a.poses, b.poses)


# --------------------------------------------------------------------------- vggt-align batch
def test_hostile_caches_through_batch_are_failed_rows(caches, tmp_path):
    """One local Ray batch: every payload in a VGGT-Long and a DA3-Streaming cache, and one
    clean sequence.  Each hostile task is one failed row naming the global and the file; the
    clean one finishes; no marker; every cache byte-identical."""
    pytest.importorskip("ray")
    from vggt_align.batch import run_batch

    lines, folders, markers = ['methods = ["host"]'], {}, []
    for host in HOSTS:
        for k, name in enumerate(NAMES):
            seq = f"{'v' if host == 'vggt-long' else 'd'}{k}"
            markers.append(tmp_path / f"marker_{seq}")
            folders[seq] = (_hostile_copy(caches[host], tmp_path / seq, host, name, markers[-1]), name)
            lines.append(f'[[sequence]]\nname = "{seq}"\nchunks = "{seq}"\ngt = "{seq}/gt_poses_kitti.txt"\n'
                         f'host = "{host}"')
    lines.append('[[sequence]]\nname = "clean"\nchunks = "clean"\ngt = "clean/gt_poses_kitti.txt"')
    shutil.copytree(caches["vggt-long"], tmp_path / "clean")
    (tmp_path / "m.toml").write_text("\n".join(lines) + "\n")
    before = {seq: folder_hashes(f) for seq, (f, _) in folders.items()}
    res = run_batch(tmp_path / "m.toml", tmp_path / "out", num_cpus=2, plots=False)
    rows = {r["sequence"]: r for r in res}
    assert rows["clean"]["status"] == "ok" and rows["clean"]["n_frames"] == 16
    for seq, (folder, name) in folders.items():
        r = rows[seq]
        assert r["status"] == "failed", r
        assert r["error"] == (f"RefusedGlobalError: chunk file {folder.resolve() / 'chunk_1.npy'} names {name}, "
                              f"which is not on the allow-list of a chunk cache (numpy arrays, dtypes and scalars, "
                              f"plain containers, None, DA3's Prediction): refused before anything in the file ran")
        assert folder_hashes(folder) == before[seq]
    assert not any(m.exists() for m in markers)


# --------------------------------------------------------------------------- fuzz
class _Hang(BaseException):
    """A case ran past its time (a BaseException: nothing on the way may swallow it)."""


@contextmanager
def _time_limit(seconds: float):
    def fire(signum, frame):
        raise _Hang(f"no answer within {seconds} s")

    old = signal.signal(signal.SIGALRM, fire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def _fuzz_cases(data: bytes, rng: np.random.Generator) -> list[tuple[str, int, int]]:
    """Seeded cases (kind, offset, xor): cuts and single-byte flips at the ``.npy`` header,
    at the pickle's opcodes (the structure) and in the array bytes."""
    header = len(data) - len(data.split(b"\n", 1)[1])       # np.save's header ends with a newline
    ops = [header + pos for _, _, pos in pickletools.genops(data[header:])]
    structure = sorted(set(range(header)) | set(ops))
    picked = rng.permutation(structure)
    cuts = sorted(set(picked[:45].tolist()) | set(rng.integers(0, len(data), 20).tolist()))
    flips = sorted(set(picked[45:165].tolist()) | set(rng.integers(header, len(data), 50).tolist()))
    return [("cut", int(n), 0) for n in cuts] + [("flip", int(o), int(rng.integers(1, 256))) for o in flips]


def test_fuzz_truncations_and_byte_flips_refuse_in_one_line_or_run_finite(caches, tmp_path, capsys, monkeypatch):
    """Over 200 cases at over 200 offsets of ``chunk_1.npy`` (seed 28), through ``vggt-align
    realign`` in this process, each within 20 s: exit 2 with one error line naming the file
    and no output folder, or exit 0 with one finite pose per frame.  Every fourth case also
    streamed.  Both outcomes occur (the cases reach past the parser)."""
    monkeypatch.setattr(realign_module.gc, "collect", lambda *a: 0)   # speed only: a collection per run,
    monkeypatch.setattr(os, "fsync", lambda fd: None)                # and a disk flush per output file
    src = caches["vggt-long"]
    data = (src / "chunk_1.npy").read_bytes()
    cases = _fuzz_cases(data, np.random.default_rng(28))
    assert len(cases) >= 200 and len({off for _, off, _ in cases}) >= 200
    folder = tmp_path / "chunks"
    shutil.copytree(src, folder)
    bad = folder / "chunk_1.npy"
    outcomes = {"refused": 0, "ran": 0}
    for k, (kind, offset, xor) in enumerate(cases):
        mutated = bytearray(data[:offset] if kind == "cut" else data)
        if kind == "flip":
            mutated[offset] ^= xor
        bad.write_bytes(bytes(mutated))
        for budget in ((chunk_run.DEFAULT_CACHE_BYTES, STREAM) if k % 4 == 0 else (chunk_run.DEFAULT_CACHE_BYTES,)):
            monkeypatch.setattr(realign_module, "scan_chunk_run",
                                lambda *a, _b=budget, **kw: scan_chunk_run(*a, **{**kw, "max_cache_bytes": _b}))
            out = tmp_path / "out"
            case = f"{kind} at {offset} (xor {xor}), budget {budget}"
            with _time_limit(20.0):
                rc = main(["-q", "realign", str(folder), "--out", str(out), "--no-sgia", "--no-pcd"])
            err = capsys.readouterr().err
            if rc == 0:
                poses = read_poses(out / "camera_poses.txt")
                assert poses.shape == (16, 4, 4) and np.isfinite(poses).all(), case
                shutil.rmtree(out)
                outcomes["ran"] += 1
                continue
            errors = [line for line in err.splitlines() if line.startswith("vggt-align realign: error: ")]
            assert rc == 2 and len(errors) == 1 and "Traceback" not in err, (case, err)
            assert "chunk_1.npy" in errors[0], (case, errors[0])
            assert not out.exists(), case
            outcomes["refused"] += 1
    assert outcomes["refused"] >= 50 and outcomes["ran"] >= 30, outcomes


@pytest.mark.parametrize("fixture", ["vggt_long_chunk_numpy1", "vggt_long_chunk_numpy2", "da3_prediction_numpy1",
                                     "da3_prediction_numpy2"])
def test_fuzz_the_readers_on_real_host_files(tmp_path, fixture):
    """Seeded cuts and byte flips of each real-format file (protocol 3 names its globals in text
    lines, protocol 4 on the stack), with a cut inside every byte of every global's name: the
    reader returns the layout's object or raises one line naming the file; a cut is never
    taken for a shortened global's name."""
    data = _host_pickle(fixture, tmp_path / "fixture").read_bytes()
    read, kind = (load_chunk_file, dict) if fixture.startswith("vggt") else (load_da3_chunk_file, object)
    rng = np.random.default_rng(28)
    path = tmp_path / "chunk_0.npy"
    header = len(data) - len(data.split(b"\n", 1)[1])
    names = {header + pos + k for op, arg, pos in pickletools.genops(data[header:]) if op.name == "GLOBAL"
             for k in range(1, len(arg) + 3)}          # the opcode's text: 'module\nname\n'
    cuts = sorted(names | set(rng.integers(0, len(data), 100).tolist()))
    cases = [("cut", int(n), 0) for n in cuts]
    cases += [("flip", int(o), int(x)) for o, x in zip(rng.integers(0, len(data), 150), rng.integers(1, 256, 150))]
    outcomes = {"read": 0, "refused": 0}
    for what, offset, xor in cases:
        mutated = bytearray(data[:offset] if what == "cut" else data)
        if what == "flip":
            mutated[offset] ^= xor
        path.write_bytes(bytes(mutated))
        with _time_limit(5.0):
            try:
                obj = read(path)
            except ChunkFileError as exc:
                msg = str(exc)
                assert str(path) in msg and "\n" not in msg, (what, offset, msg)
                assert what == "flip" or not isinstance(exc, RefusedGlobalError), (what, offset, msg)
                outcomes["refused"] += 1
                continue
        assert isinstance(obj, kind), (what, offset)
        outcomes["read"] += 1
    assert outcomes["refused"] >= len(cuts) and outcomes["read"] >= 1, outcomes
