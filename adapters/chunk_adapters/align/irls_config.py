"""VGGT-Long's alignment settings: :class:`IRLSConfig`, its defaults and the config-dict reader.

The one home of the host's IRLS defaults (``configs/base_config.yaml``: ``IRLS: {delta: 0.1,
max_iters: 5, tol: '1e-9'}``, ``align_method: 'numba'``, ``using_sim3: True``); the in-tree
loop's :func:`~chunk_adapters.reference_hosts.vggt_long.default_config` and the fits in
:mod:`chunk_adapters.align.irls` take them from here.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Mapping

import numpy as np

__all__ = ["IRLSConfig", "IRLS_DEFAULTS", "ALIGN_METHODS", "SCALE_RULES", "irls_config_from_host"]

#: VGGT-Long's ``align_method`` values (the numerical path), and their working precision.
ALIGN_METHODS = {"numba": np.float32, "numpy": np.float64}
#: How the scale of a fit is measured: the host's spread ratio, or Umeyama's least squares.
SCALE_RULES = ("spread", "umeyama")


@dataclass(frozen=True)
class IRLSConfig:
    """The alignment settings, with VGGT-Long's defaults (``configs/base_config.yaml``).

    :param delta: Huber threshold, in chunk a's units (``Model.IRLS.delta``).
    :param max_iters: at most this many reweighting iterations (``Model.IRLS.max_iters``).
    :param tol: the stopping tolerance (``Model.IRLS.tol``).
    :param using_sim3: Sim(3) fit (True) or SE(3) with s = 1 (``Model.using_sim3``).
    :param align_method: 'numba' (float32, the host's default) or 'numpy' (float64).
    :param scale_rule: 'spread' (the host's) or 'umeyama' (our variant; not the host's).
    """

    delta: float = 0.1
    max_iters: int = 5
    tol: float = 1e-9
    using_sim3: bool = True
    align_method: str = "numba"
    scale_rule: str = "spread"

    def __post_init__(self) -> None:
        if self.align_method not in ALIGN_METHODS:
            raise ValueError(f"align_method {self.align_method!r}: supported are {sorted(ALIGN_METHODS)}")
        if self.scale_rule not in SCALE_RULES:
            raise ValueError(f"scale_rule {self.scale_rule!r}: supported are {list(SCALE_RULES)}")

    @property
    def with_scale(self) -> bool:
        """True for a Sim(3) fit (the same as ``using_sim3``)."""
        return bool(self.using_sim3)

    @property
    def dtype(self) -> type:
        """The working precision of ``align_method``."""
        return ALIGN_METHODS[self.align_method]


#: The defaults, as a mapping of field name to value (the one home of VGGT-Long's IRLS defaults).
IRLS_DEFAULTS: dict[str, Any] = {f.name: f.default for f in fields(IRLSConfig)}


def irls_config_from_host(config: Mapping[str, Any] | None) -> IRLSConfig:
    """Read a VGGT-Long config dict into an :class:`IRLSConfig`.

    Keys (VGGT-Long's): ``Model.IRLS.{delta, max_iters, tol}`` (``tol`` may be the YAML string
    ``'1e-9'``; it is parsed as a number, never evaluated), ``Model.using_sim3`` and
    ``Model.align_method`` ('numba' | 'numpy').  The later host layout is read too:
    ``Model.align_method`` 'sim3' | 'se3' with ``Model.align_lib`` 'numba' | 'numpy'.  Our own
    option: ``Model.IRLS.scale_rule`` ('spread', the default, or 'umeyama').  Missing keys take
    :data:`IRLS_DEFAULTS`.

    :raises ValueError: naming the key, on a wrong type or value.
    """
    if config is not None and not isinstance(config, Mapping):
        raise ValueError(f"config: expected a VGGT-Long config dict, got {type(config).__name__}")
    model = (config or {}).get("Model", {})
    if not isinstance(model, Mapping):
        raise ValueError(f"config['Model']: expected a mapping, got {type(model).__name__}")
    irls = model.get("IRLS", {})
    if irls is None:
        irls = {}
    if not isinstance(irls, Mapping):
        raise ValueError(f"config['Model']['IRLS']: expected a mapping, got {type(irls).__name__}")
    d = IRLS_DEFAULTS
    tol = _config_number(irls, "tol", d["tol"], lambda v: v >= 0, ">= 0")
    delta = _config_number(irls, "delta", d["delta"], lambda v: v > 0, "> 0")
    max_iters = _config_number(irls, "max_iters", d["max_iters"], lambda v: v >= 0 and v == int(v), "an integer >= 0")
    using_sim3 = model.get("using_sim3", d["using_sim3"])
    if not isinstance(using_sim3, (bool, np.bool_)):
        raise ValueError(f"config['Model']['using_sim3'] must be True or False, got {using_sim3!r}")
    method = model.get("align_method", d["align_method"])
    if method in ("sim3", "se3"):  # the later layout: the fit in align_method, the numerics in align_lib
        if "using_sim3" in model and bool(using_sim3) != (method == "sim3"):
            raise ValueError(f"config['Model']: align_method {method!r} contradicts using_sim3 {using_sim3!r}")
        using_sim3 = method == "sim3"
        method = model.get("align_lib", d["align_method"])
        key = "align_lib"
    else:
        key = "align_method"
    if method not in ALIGN_METHODS:
        raise ValueError(f"config['Model']['{key}'] = {method!r}: supported are 'numba' and 'numpy'"
                         + (" (or the fits 'sim3' and 'se3' with align_lib)" if key == "align_method" else ""))
    rule = irls.get("scale_rule", d["scale_rule"])
    if rule not in SCALE_RULES:
        raise ValueError(f"config['Model']['IRLS']['scale_rule'] = {rule!r}: supported are {list(SCALE_RULES)}")
    return IRLSConfig(delta=delta, max_iters=int(max_iters), tol=tol, using_sim3=bool(using_sim3),
                      align_method=str(method), scale_rule=str(rule))


def _config_number(section: Mapping[str, Any], key: str, default: float, ok, rule: str) -> float:
    """``config['Model']['IRLS'][key]`` as a finite float (numbers and numeric strings)."""
    raw = section.get(key, default)
    try:
        if isinstance(raw, bool):
            raise TypeError
        v = float(raw.strip()) if isinstance(raw, str) else float(raw)
    except (TypeError, ValueError):
        raise ValueError(f"config['Model']['IRLS']['{key}'] must be a number, got {raw!r}") from None
    if not np.isfinite(v) or not ok(v):
        raise ValueError(f"config['Model']['IRLS']['{key}'] must be {rule}, got {raw!r}")
    return v
