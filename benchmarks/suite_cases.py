"""Scenarios of the benchmark suite: how a ground-truth trajectory and a simulator
configuration are turned into the baseline and the robustness cases.

* ``baseline``: the KITTI trajectory as recorded, the simulator's default error model.
* ``occluded``: a near full-width obstacle hides the ground in 30 % of the chunks
  (:func:`chunk_adapters.sim.model.occlusion_windows`, chosen per seed; chunk 0 stays clear).
* ``slope``: the road climbs and descends.  The simulator has no slope option; its road is
  the plane through each frame's direction of motion, so a pitched *trajectory* gives a
  pitched road.  :func:`add_slope` lifts every camera by a smooth elevation profile of the
  horizontal path length ``s``, ``e(s) = A L / (2 pi) (1 - cos(2 pi s / L))`` (grade
  ``e'(s) = A sin(2 pi s / L)``, between -A and +A; defaults A = 4 %, L = 400 m, so
  hills of ``A L / pi`` ~ 5 m), and pitches each camera about its lateral axis by
  ``atan(e'(s))`` so it keeps looking along the road, as a car's camera does.  Within a
  60-frame chunk the grade changes by up to a few percent, so the chunk's ground is no
  longer one plane.
* ``climb``: a long steady climb.  :func:`add_climb` lifts every camera by ``grade * s``
  (3 %: 30 m per km of horizontal path) and pitches it by ``atan(grade)``, so the road's
  normal in the world tilts by 1.7 degrees toward the heading and turns with it on every bend.
* ``attitude_drift``: the simulator's pitch and roll drift on (``SimConfig.attitude_drift``,
  :data:`ATTITUDE_DRIFT`): every chunk bends by ``N(0.3, 0.1)`` degrees of pitch and
  ``N(-0.2, 0.1)`` of roll across its frames, and each seam adds ``N(0, 0.1)`` degrees of
  each (see :mod:`chunk_adapters.sim.attitude_drift`).
* ``stops``: the car stands still.  :func:`add_stops` repeats the pose at 25 %, 50 % and
  75 % of the sequence 60 extra times (three stops of about 6 s at KITTI's 10 Hz); the
  simulator's per-frame noise still differs frame to frame, as a real standing camera's
  predictions would.  Chunks that barely move get no scale ratio (see
  :func:`vggt_align.evaluation.chunk_scale_ratios`).
* ``zero_mean_bias`` and ``varying_bias``: the host's error model changed.  The baseline's
  host has a constant bias: each chunk's scale grows by ``b_k ~ N(+4 %, 1 %)`` across it,
  so every overlap scale is a few percent too large, always in the same direction (this is
  exactly the per-step bias that SGIA's global solve estimates).  ``zero_mean_bias`` draws
  ``b_k ~ N(0, 4 %)`` (as large, but no preferred direction); ``varying_bias`` has
  ``b_k = N(0, 1 %) + 4 % sin(2 pi t / 600 frames)`` (a bias that changes sign every
  30 s of driving).  Both are ``SimConfig`` fields (``scale_bias_*``).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from chunk_adapters.sim.attitude_drift import AttitudeDrift
from chunk_adapters.sim.model import SimConfig, occlusion_windows

__all__ = ["CASES", "CASE_LABELS", "ATTITUDE_DRIFT", "add_slope", "add_climb", "add_elevation", "add_stops", "horizontal_arc", "build_case"]

CASES = ("baseline", "occluded", "slope", "stops", "zero_mean_bias", "varying_bias", "climb", "attitude_drift")

CASE_LABELS = {
    "baseline": "baseline",
    "occluded": "ground occluded in 30 % of chunks",
    "slope": "slopes (grade +-4 %, 400 m period)",
    "stops": "3 stops of 60 frames",
    "zero_mean_bias": "zero-mean host error (b ~ N(0, 4 %))",
    "varying_bias": "slowly varying host bias (4 % sine, 600 frames)",
    "climb": "long steady climb (grade 3 %)",
    "attitude_drift": "pitch/roll drift (bend 0.3/-0.2 deg per chunk, seams 0.1 deg)",
}

#: ``SimConfig`` changes of the error-model cases.
ERROR_MODELS = {
    "zero_mean_bias": {"scale_bias_mean": 0.0, "scale_bias_std": 0.04},
    "varying_bias": {"scale_bias_mean": 0.0, "scale_bias_std": 0.01, "scale_bias_wave_amplitude": 0.04,
                     "scale_bias_wave_period": 600.0},
}

OCCLUSION_RATIO = 0.3
SLOPE_GRADE = 0.04
SLOPE_PERIOD_M = 400.0
CLIMB_GRADE = 0.03
#: the pitch / roll drift of the ``attitude_drift`` case (degrees; see AttitudeDrift)
ATTITUDE_DRIFT = AttitudeDrift(pitch_bend_deg=0.3, roll_bend_deg=-0.2, bend_std_deg=0.1, seam_pitch_std_deg=0.1,
                               seam_roll_std_deg=0.1)
STOP_FRACTIONS = (0.25, 0.5, 0.75)
STOP_FRAMES = 60

# World frame of a KITTI pose file: the first camera's (x right, y down, z forward).
_UP = np.array([0.0, -1.0, 0.0])


def horizontal_arc(T: np.ndarray) -> np.ndarray:
    """(N,) cumulative path length in the world's horizontal (x, z) plane, metres."""
    c = np.asarray(T, dtype=np.float64)[:, :3, 3]
    step = np.diff(c, axis=0)
    step = step - np.outer(step @ _UP, _UP)
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(step, axis=1))])


def _rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    k = axis / np.linalg.norm(axis)
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * (K @ K)


def add_slope(T: np.ndarray, grade: float = SLOPE_GRADE, period_m: float = SLOPE_PERIOD_M,
              heading_baseline_m: float = 4.0) -> np.ndarray:
    """The trajectory on a rolling road: elevation ``e(s)`` added along the world's up axis
    and every camera pitched by ``atan(e'(s))`` about its horizontal lateral axis.

    :param T: (N,4,4) camera-to-world poses (KITTI axes, metres).
    :param grade: peak grade A (0.04 = 4 %).
    :param period_m: horizontal path length L of one climb-and-descent.
    :param heading_baseline_m: the heading at a frame is the horizontal chord between the
        points this far behind and ahead along the path (defined while the car stands).
    :return: (N,4,4) new camera-to-world poses.
    """
    s = horizontal_arc(T)
    w = 2.0 * np.pi / period_m
    return add_elevation(T, grade / w * (1.0 - np.cos(w * s)), grade * np.sin(w * s), heading_baseline_m)


def add_climb(T: np.ndarray, grade: float = CLIMB_GRADE, heading_baseline_m: float = 4.0) -> np.ndarray:
    """The trajectory on a long steady climb: ``e(s) = grade * s`` added along the world's up
    axis (s the horizontal path length, metres) and every camera pitched by ``atan(grade)``
    about its horizontal lateral axis.  The road's normal in the world then tilts by the
    grade toward the heading and turns with it on every bend.

    :param T: (N,4,4) camera-to-world poses (KITTI axes, metres).
    :param grade: the constant grade (0.03 = 3 %; negative descends).
    :return: (N,4,4) new camera-to-world poses.
    """
    s = horizontal_arc(T)
    return add_elevation(T, grade * s, np.full_like(s, grade), heading_baseline_m)


def add_elevation(T: np.ndarray, elevation: np.ndarray, slope: np.ndarray,
                  heading_baseline_m: float = 4.0) -> np.ndarray:
    """Every camera lifted by ``elevation`` (N,) metres along the world's up axis and pitched
    by ``atan(slope)`` (N,) about its horizontal lateral axis (the heading: the horizontal
    chord over ``heading_baseline_m`` of path around the frame)."""
    T = np.asarray(T, dtype=np.float64)
    n = len(T)
    s = horizontal_arc(T)
    c = T[:, :3, 3]
    ahead = np.clip(np.searchsorted(s, s + heading_baseline_m / 2, side="left"), 0, n - 1)
    behind = np.clip(np.searchsorted(s, s - heading_baseline_m / 2, side="right") - 1, 0, n - 1)
    out = T.copy()
    last_heading = None
    for i in range(n):
        h = c[ahead[i]] - c[behind[i]]
        h = h - (h @ _UP) * _UP
        if np.linalg.norm(h) < 1e-6:        # no motion at all around this frame
            h = last_heading if last_heading is not None else T[i, :3, 2] - (T[i, :3, 2] @ _UP) * _UP
        h = h / np.linalg.norm(h)
        last_heading = h
        R_pitch = _rotation_about(np.cross(h, _UP), float(np.arctan(slope[i])))
        out[i, :3, :3] = R_pitch @ T[i, :3, :3]
        out[i, :3, 3] = c[i] + elevation[i] * _UP
    return out


def add_stops(T: np.ndarray, fractions=STOP_FRACTIONS, frames: int = STOP_FRAMES) -> tuple[np.ndarray, list]:
    """The trajectory with the pose at each ``fraction`` of the sequence repeated ``frames``
    extra times (the car stands still there).

    :return: ((N + len(fractions) * frames, 4, 4) poses, [(first, end) frame range of each
        stop in the new sequence]).
    """
    T = np.asarray(T, dtype=np.float64)
    at = sorted({int(round(f * (len(T) - 1))) for f in fractions})
    parts, stops, prev, offset = [], [], 0, 0
    for i in at:
        parts.append(T[prev:i + 1])
        parts.append(np.repeat(T[i:i + 1], frames, axis=0))
        stops.append((i + offset, i + offset + frames + 1))
        offset += frames
        prev = i + 1
    parts.append(T[prev:])
    return np.concatenate(parts, axis=0), stops


def build_case(case: str, gt: np.ndarray, config: SimConfig, chunk_size: int, overlap: int,
               seed: int) -> tuple[np.ndarray, SimConfig, dict]:
    """(ground-truth poses, simulator config, description) of one case for one seed."""
    if case == "baseline":
        return gt, config, {}
    if case == "occluded":
        wins = occlusion_windows(len(gt), chunk_size, overlap, OCCLUSION_RATIO, seed=seed)
        return gt, replace(config, occluded_frames=wins), {"occluded_windows": [list(w) for w in wins],
                                                           "occlusion_ratio": OCCLUSION_RATIO}
    if case == "slope":
        sl = add_slope(gt)
        rise = sl[:, :3, 3] @ _UP - gt[:, :3, 3] @ _UP
        return sl, config, {"grade": SLOPE_GRADE, "period_m": SLOPE_PERIOD_M,
                            "max_added_elevation_m": float(rise.max())}
    if case == "climb":
        cl = add_climb(gt)
        rise = cl[:, :3, 3] @ _UP - gt[:, :3, 3] @ _UP
        return cl, config, {"grade": CLIMB_GRADE, "total_added_elevation_m": float(rise[-1])}
    if case == "attitude_drift":
        return gt, replace(config, attitude_drift=ATTITUDE_DRIFT), {"attitude_drift": ATTITUDE_DRIFT.to_dict()}
    if case == "stops":
        st, stops = add_stops(gt)
        return st, config, {"stops": [list(x) for x in stops], "stop_frames": STOP_FRAMES}
    if case in ERROR_MODELS:
        return gt, replace(config, **ERROR_MODELS[case]), {"sim_config": dict(ERROR_MODELS[case])}
    raise ValueError(f"unknown case {case!r}; known: {CASES}")
