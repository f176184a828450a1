"""Input validation at the boundaries, each with its exact message naming field and value:
ChunkPrediction, chunk files, CLI arguments and the configs (SGIAConfig, TTAConfig,
SimConfig, the VGGT-Long config dict).  Complements test_prediction.py,
test_realign_cli.py, test_sgia_config.py and test_tta_params.py (not repeated here)."""

from __future__ import annotations

import re

import numpy as np
import pytest

import sgia_plugin as sgia
from chunk_adapters.align.irls import irls_config_from_host
from chunk_adapters.core.prediction import ChunkPrediction, ChunkValidationError
from chunk_adapters.io.chunk_io import ChunkFileError, load_chunk_file
from chunk_adapters.reference_hosts.vggt_long import VGGT_Long
from chunk_adapters.sim.model import SimConfig, SimulatedModel
from chunk_adapters.sim.run import simulate_chunks
from vggt_align.cli import main
from vggt_align.realign import infer_chunking


def chunk(F=3, H=4, W=5) -> ChunkPrediction:
    return ChunkPrediction(world_points=np.zeros((F, H, W, 3), np.float32), conf=np.ones((F, H, W), np.float32),
                           cam_to_world=np.tile(np.eye(4), (F, 1, 1)), frame_indices=np.arange(F))


def raises(exc, text):
    """pytest.raises matching ``text`` literally."""
    return pytest.raises(exc, match=re.escape(text))


# ----------------------------------------------------------------------------- ChunkPrediction
def test_negative_confidences_are_named_with_count_and_minimum():
    c = chunk()
    c.conf[1, 2, 3] = -2.0
    with raises(ChunkValidationError, "conf: 1 of 60 values are negative (min -2); confidences must be >= 0 "
                                      "(VGGT's are >= 1)"):
        c.validate()
    with raises(ChunkValidationError, "conf: 1 of 60 values are negative"):
        c.validate(require_usable=False)      # never acceptable


def test_zero_confidences_everywhere_mean_no_usable_pixel():
    c = chunk()
    c.conf[:] = 0.0
    with raises(ChunkValidationError, "conf: no pixel has a positive confidence (all 60 finite values are 0)"):
        c.validate()
    c.validate(require_usable=False)          # realign accepts it: that chunk's pairs fall back
    c.conf[0, 0, 0] = 1e-3
    c.validate()                               # one usable pixel is enough for validation


def test_inf_counts_as_nonfinite_and_conf_nan_ratio_is_named():
    c = chunk()
    c.world_points[:] = np.inf
    with raises(ChunkValidationError, "world_points: 100.0% of values are NaN/inf (limit 50%)"):
        c.validate()
    c = chunk()
    c.conf[:2] = np.nan
    with raises(ChunkValidationError, "conf: 66.7% of values are NaN/inf (limit 50%)"):
        c.validate()
    with raises(ChunkValidationError, "world_points: 100.0% of values are NaN/inf (limit 90%)"):
        c2 = chunk()
        c2.world_points[:] = np.nan
        c2.validate(max_nonfinite_ratio=0.9)


def test_all_nan_points_pass_with_require_usable_false_but_nan_poses_never_do():
    c = chunk()
    c.world_points[:] = np.nan
    c.conf[:] = np.nan
    c.validate(require_usable=False)
    c.validate_structure()
    c.cam_to_world[1, 0, 3] = np.nan
    with raises(ChunkValidationError, "cam_to_world[1]: contains NaN/inf (1 of 3 poses)"):
        c.validate(require_usable=False)


@pytest.mark.parametrize("edit,text", [
    (lambda P: P.__setitem__((2, 3, 2), 1.0), "cam_to_world[2]: last row is [0.0, 0.0, 1.0, 1.0], expected [0, 0, 0, 1]"),
    (lambda P: P.__setitem__((0, 0, 0), -1.0), "cam_to_world[0]: rotation block is not rigid (det=-1.000000, "),
    (lambda P: P.__setitem__((1, slice(0, 3), slice(0, 3)), 0.0), "cam_to_world[1]: rotation block is not rigid "
                                                                  "(det=0.000000, "),
])
def test_non_rigid_poses_name_the_frame_and_the_determinant(edit, text):
    c = chunk()
    edit(c.cam_to_world)
    with raises(ChunkValidationError, text):
        c.validate()
    c.validate(check_rigid=False)             # rigidity is the only complaint


def test_empty_and_single_frame_chunks():
    with raises(ChunkValidationError, "world_points: the chunk is empty (0 frames)"):
        chunk(F=0).validate()
    with raises(ChunkValidationError, "world_points: empty image size 0x5"):
        chunk(H=0).validate()
    one = chunk(F=1).validate()               # a single-frame chunk is a valid prediction ...
    assert one.num_frames == 1


def test_dtype_and_structure_messages():
    c = chunk()
    c.world_points = c.world_points.astype(np.complex64)
    with raises(ChunkValidationError, "world_points: expected a float array, got dtype complex64"):
        c.validate_structure()
    c = chunk()
    c.conf = None
    with raises(ChunkValidationError, "conf: expected a numeric array, got dtype object"):
        c.validate()
    c = chunk()
    c.depth = np.zeros((3, 4, 6))
    with raises(ChunkValidationError, "depth: expected shape (3,4,5), got (3, 4, 6)"):
        c.validate_structure()


# ----------------------------------------------------------------------------- chunk files
@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    d = tmp_path_factory.mktemp("files") / "chunks"
    simulate_chunks(d, None, 20, 5, SimConfig(height=12, width=40), max_frames=70)
    return d


@pytest.mark.parametrize("keep", [0.0, 0.01, 0.1, 0.5, 0.9, 0.999])
def test_truncated_chunk_files_always_give_a_chunk_file_error_naming_the_file(cache, tmp_path, keep):
    """A chunk file cut at 0 %, 1 %, 10 %, 50 %, 90 %, 99.9 % of its bytes."""
    data = (cache / "chunk_1.npy").read_bytes()
    p = tmp_path / "chunk_1.npy"
    p.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(ChunkFileError) as e:
        load_chunk_file(p)
    msg = str(e.value)
    assert str(p) in msg and ("truncated" in msg or "cannot be read" in msg), msg


def test_chunk_file_content_errors(tmp_path):
    p = tmp_path / "chunk_0.npy"
    np.save(p, np.zeros(3))
    with raises(ChunkFileError, f"chunk file {p} does not hold a VGGT-Long chunk dict (got ndarray)"):
        load_chunk_file(p)
    np.save(p, {"world_points": np.zeros((2, 2, 2, 3)), "world_points_conf": np.ones((2, 2, 2))},
            allow_pickle=True)
    with raises(ChunkFileError, f"chunk file {p}: missing key 'extrinsic'"):
        load_chunk_file(p)
    with raises(ChunkFileError, f"chunk file not found: {tmp_path / 'chunk_9.npy'}"):
        load_chunk_file(tmp_path / "chunk_9.npy")


def _broken_copy(cache, tmp_path, index, edit):
    d = tmp_path / "broken"
    d.mkdir()
    for p in cache.glob("chunk_*.npy"):
        data = np.load(p, allow_pickle=True).item()
        if p.name == f"chunk_{index}.npy":
            edit(data)
        np.save(d / p.name, data, allow_pickle=True)
    return d


@pytest.mark.parametrize("index,edit,text", [
    (2, lambda d: d.__setitem__("world_points_conf", d["world_points_conf"][:, :5]),
     "chunk_2.npy: conf: expected shape (20,12,40), got (20, 5, 40)"),
    (1, lambda d: d["extrinsic"].__setitem__((3, 0, 3), np.nan), "chunk_1.npy: cam_to_world[3]: contains NaN/inf"),
    (3, lambda d: d["extrinsic"].__setitem__((4, slice(0, 3), slice(0, 3)), d["extrinsic"][4, :3, :3] * 1.1),
     "chunk_3.npy: cam_to_world[4]: rotation block is not rigid (det=1.331000"),
    (0, lambda d: d["world_points_conf"].__setitem__((0, 0, 0), -1.0), "chunk_0.npy: conf: 1 of 9600 values are "
                                                                      "negative (min -1)"),
    (4, lambda d: d.__setitem__("world_points", d["world_points"].astype(np.complex64)),
     "chunk_4.npy: world_points: expected a float array, got dtype complex64"),
])
def test_realign_refuses_malformed_chunk_files_up_front(cache, tmp_path, capsys, index, edit, text):
    """Every chunk file is validated before alignment starts; exit 2 naming file and field."""
    d = _broken_copy(cache, tmp_path, index, edit)
    with raises(ChunkFileError, text):
        infer_chunking(d, 5)
    assert main(["realign", str(d), "--overlap", "5", "--out", str(tmp_path / "o")]) == 2
    assert text in capsys.readouterr().err
    assert not (tmp_path / "o").exists()          # nothing was written


def test_realign_accepts_all_nan_points_and_zero_confidences(cache, tmp_path):
    """NaN points / zero confidences are a fault of the model, not of the file: accepted
    up front (the pairs fall back, see test_fault_injection.py)."""
    def nan_and_zero(d):
        d["world_points"][:] = np.nan
        d["world_points_conf"][:] = 0.0
    d = _broken_copy(cache, tmp_path, 2, nan_and_zero)
    assert infer_chunking(d, 5)[:3] == (20, 5, 70)


def test_single_frame_and_empty_chunk_folders(tmp_path, capsys):
    gt = np.tile(np.eye(4), (3, 1, 1))
    gt[:, 2, 3] = np.arange(3.0)
    one = tmp_path / "one"
    one.mkdir()
    np.save(one / "chunk_0.npy", SimulatedModel(gt, SimConfig(height=8, width=8)).predict_chunk([0]),
            allow_pickle=True)
    assert main(["realign", str(one), "--overlap", "1", "--out", str(tmp_path / "o")]) == 2
    assert ("has 1 frame: a chunk needs at least 2 frames (pairs are aligned on an overlap of >= 1 frame, fewer "
            "than the chunk size)") in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["realign", str(empty), "--out", str(tmp_path / "o")]) == 2
    assert f"no chunk_<i>.npy files in {empty}" in capsys.readouterr().err


# ----------------------------------------------------------------------------- CLI arguments
@pytest.mark.parametrize("argv,text", [
    (["realign", "C", "--out", "O", "--overlap", "0"], "argument --overlap: must be a positive integer, got 0"),
    (["realign", "C", "--out", "O", "--overlap", "ten"], "argument --overlap: must be a positive integer, got 'ten'"),
    (["realign", "C", "--out", "O", "--alpha", "1.5"], "argument --alpha: must be in [0, 1], got 1.5"),
    (["realign", "C", "--out", "O", "--alpha", "nan"], "argument --alpha: must be a number in [0, 1], got 'nan'"),
    (["realign", "C", "--out", "O", "--camera-height", "-1"], "argument --camera-height: must be a positive number, "
                                                              "got -1"),
    (["realign", "C", "--out", "O", "--camera-height", "inf"], "argument --camera-height: must be a positive number, "
                                                               "got 'inf'"),
    (["realign", "C", "--out", "O", "--seed", "-1"], "argument --seed: must be an integer >= 0, got -1"),
    (["realign", "C", "--out", "O", "--sgia", "--no-sgia"], "argument --no-sgia: not allowed with argument --sgia"),
    (["simulate", "--out", "O", "--chunk-size", "0"], "argument --chunk-size: must be a positive integer, got 0"),
    (["simulate", "--out", "O", "--occlusion-ratio", "2"], "argument --occlusion-ratio: must be in [0, 1], got 2"),
    (["simulate", "--out", "O", "--seed", "x"], "argument --seed: must be an integer >= 0, got 'x'"),
    (["eval", "--gt", "G", "--est", "E", "--overlap", "-2"], "argument --overlap: must be >= 0, got -2"),
    (["demo", "--overlap", "0"], "argument --overlap: must be a positive integer, got 0"),
])
def test_cli_argument_errors_exit_2_naming_the_argument(argv, text, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    assert text in capsys.readouterr().err


def test_cli_semantic_errors_exit_2_with_a_message(cache, tmp_path, capsys):
    out = tmp_path / "o"
    cases = [
        (["realign", str(cache), "--overlap", "25", "--out", str(out)],
         "--overlap 25 must be in [1, chunk size 20) (chunk size from chunk_0.npy)"),
        (["realign", str(cache), "--overlap", "5", "--out", str(out), "--camera-height", "1.65"],
         "--camera-height needs --sgia (the metric scale comes from the ground height)"),
        (["simulate", "--out", str(tmp_path / "s"), "--chunk-size", "10", "--overlap", "0"],
         "--overlap 0: chunks must share at least 1 frame to be aligned"),
    ]
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    cases.append((["realign", str(cache), "--overlap", "5", "--out", str(a_file)],
                  f"--out {a_file} exists and is not a folder"))
    for argv, text in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert f"vggt-align {argv[0]}: error: {text}" in err, err


# ----------------------------------------------------------------------------- configs
@pytest.mark.parametrize("cfg,text", [
    ({"Model": {"chunk_size": "sixty", "overlap": 30}}, "config['Model']['chunk_size'] must be an integer, got 'sixty'"),
    ({"Model": {"chunk_size": 60.5, "overlap": 30}}, "config['Model']['chunk_size'] must be an integer, got 60.5"),
    ({"Model": {"chunk_size": 60, "overlap": True}}, "config['Model']['overlap'] must be an integer, got True"),
    ({"Model": {"chunk_size": 60, "overlap": 0}}, "config['Model']['overlap'] must be >= 1 (pairs are aligned on it), "
                                                  "got 0"),
    ({"Model": {"chunk_size": 60, "overlap": 60}}, "[SETTING ERROR] Overlap (60) must be less than chunk size (60)"),
    ({"Model": {"chunk_size": 1, "overlap": 0}}, "config['Model']['chunk_size'] must be >= 2, got 1"),
    ({"Model": {"chunk_size": 60, "overlap": 30, "IRLS": {"tol": "__import__('os')"}}},
     "config['Model']['IRLS']['tol'] must be a number, got \"__import__('os')\""),
    ({"Model": {"chunk_size": 60, "overlap": 30, "IRLS": {"delta": 0}}}, "config['Model']['IRLS']['delta'] must be "
                                                                         "> 0, got 0"),
    ({"Model": {"chunk_size": 60, "overlap": 30, "IRLS": {"max_iters": -1}}},
     "config['Model']['IRLS']['max_iters'] must be an integer >= 0, got -1"),
    ({"Model": {"chunk_size": 60, "overlap": 30, "IRLS": [1, 2]}}, "config['Model']['IRLS']: expected a mapping, "
                                                                    "got list"),
    ({"Model": {"chunk_size": 60, "overlap": 30, "align_method": "affine"}},
     "config['Model']['align_method'] = 'affine': supported are 'numba' and 'numpy'"),
    ([("Model", 1)], "config: expected a VGGT-Long config dict, got list"),
])
def test_vggt_long_config_dict_errors_name_the_key_and_value(tmp_path, cfg, text):
    with raises(ValueError, text):
        VGGT_Long(None, tmp_path, cfg, img_list=["a.png"])


def test_irls_tol_string_is_parsed_never_evaluated():
    assert irls_config_from_host({"Model": {"IRLS": {"tol": "1e-9"}}}).tol == 1e-9
    assert irls_config_from_host({"Model": {"IRLS": {"tol": " 1E-6 "}}}).tol == 1e-6
    with raises(ValueError, "config['Model']['IRLS']['tol'] must be a number, got '2**-30'"):
        irls_config_from_host({"Model": {"IRLS": {"tol": "2**-30"}}})


@pytest.mark.parametrize("kw,text", [
    ({"seed": -1}, "SimConfig.seed must be an integer >= 0, got -1"),
    ({"height": 16.5}, "SimConfig.height must be an integer, got 16.5"),
    ({"depth_noise": -0.01}, "SimConfig.depth_noise must be >= 0, got -0.01"),
    ({"rot_noise_deg": float("nan")}, "SimConfig.rot_noise_deg must be a finite number, got nan"),
    ({"hfov_deg": 180.0}, "SimConfig.hfov_deg must be in (0, 180), got 180.0"),
    ({"facade_amplitude": 7.0}, "SimConfig.facade_amplitude must be less than facade_distance (7.0), got 7.0"),
    ({"scale_bias_mean": 2.5}, "SimConfig.scale_bias_mean must be in (-2, 2) (a chunk's scale stays positive), "
                               "got 2.5"),
    ({"sky_conf": 0.0}, "SimConfig.sky_conf must be positive, got 0.0"),
    ({"occluded_frames": ((5, 2),)}, "SimConfig.occluded_frames: range (5, 2) must have 0 <= start < end"),
    ({"occluded_frames": (3,)}, "SimConfig.occluded_frames must be ((start, end), ...) frame ranges, got (3,)"),
    ({"outlier_ratio": 1.0}, "SimConfig.outlier_ratio must be in [0, 1), got 1.0"),
])
def test_sim_config_errors_name_the_field_and_value(kw, text):
    with raises(ValueError, text):
        SimConfig(**kw).validate()




@pytest.mark.parametrize("kw,text", [
    ({"rho": float("nan")}, "SGIAConfig.rho=nan: must be in (0, 1]"),
    ({"alpha": "0.5"}, "SGIAConfig.alpha='0.5': must be in [0, 1]"),
    ({"candidate_budget": 2.5}, "SGIAConfig.candidate_budget=2.5: must be an integer >= 1"),
    ({"seed": True}, "SGIAConfig.seed=True: must be an integer >= 0"),
    ({"camera_height": float("inf")}, "SGIAConfig.camera_height=inf: must be None or a positive height in metres"),
    ({"camera_down": (0.0, 1.0)}, "SGIAConfig.camera_down=(0.0, 1.0): must be a non-zero 3-vector"),
])
def test_sgia_config_errors_name_the_field_and_value(kw, text):
    with raises(ValueError, text):
        sgia.SGIAConfig(**kw)


@pytest.mark.parametrize("field", ["use_width", "adaptive_alpha", "local_refine"])
def test_sgia_config_rejects_non_bool_flags(field):
    with pytest.raises(ValueError, match=f"SGIAConfig.{field}"):
        sgia.SGIAConfig(**{field: "false"})


def test_sgia_config_camera_down_message_names_the_field():
    with pytest.raises(ValueError, match=r"SGIAConfig\.camera_down"):
        sgia.SGIAConfig(camera_down=(0.0, "x", 1.0))


def test_sgia_config_accepts_numpy_scalars():
    c = sgia.SGIAConfig(ransac_iterations=np.int64(64), rho=np.float32(0.3))
    assert c.ransac_iterations == 64
