"""The guards of the hook contract: plugin managers, guarded entry-point loading, guarded
hook calls and the validators of hook answers.

Every adapter calls hooks through :func:`call_guarded`, each plugin inside its own guard, so
a plugin that raises or answers nonsense never stops the host; docs/reliability.md.
"""

from __future__ import annotations

import importlib.metadata
import logging
import math
import os
import types
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import pluggy

from chunk_adapters.core import hookspecs
from chunk_adapters.core.hookspecs import ENTRY_POINT_GROUP, PROJECT_NAME
from chunk_adapters.core.records import Ledger
from chunk_adapters.core.sim3 import is_rotation

log = logging.getLogger(__name__)

__all__ = [
    "make_plugin_manager",
    "load_entry_point_plugins",
    "register_entry_point_plugins",
    "entry_points_enabled",
    "NO_ENTRY_POINTS_ENV",
    "Attachment",
    "call_guarded",
    "call_guarded_answer",
    "plugin_label",
    "valid_sim3",
    "valid_sim3_list",
    "sim3_problem",
]


def make_plugin_manager() -> pluggy.PluginManager:
    """A fresh manager with this distribution's hook specs."""
    pm = pluggy.PluginManager(PROJECT_NAME)
    pm.add_hookspecs(hookspecs)
    return pm


#: Set to 1 (or true/yes/on) to stop ``attach()`` from loading entry-point plugins.
NO_ENTRY_POINTS_ENV = "VGGT_ALIGN_NO_ENTRY_POINTS"
_TRUE, _FALSE = ("1", "true", "yes", "on"), ("", "0", "false", "no", "off")


def entry_points_enabled(requested: bool | None = None) -> bool:
    """Whether entry-point plugins are loaded: ``requested`` when it is True or False, else
    not when the environment variable :data:`NO_ENTRY_POINTS_ENV` is set to a true value.

    Raises:
        ValueError: the variable holds something else than 1/0, true/false, yes/no, on/off.
    """
    if requested is not None:
        if not isinstance(requested, bool):
            raise TypeError(f"entry_points must be True, False or None, got {requested!r}")
        return requested
    raw = os.environ.get(NO_ENTRY_POINTS_ENV, "")
    value = raw.strip().lower()
    if value in _TRUE:
        return False
    if value in _FALSE:
        return True
    raise ValueError(f"{NO_ENTRY_POINTS_ENV}={raw!r}: expected 1/0, true/false, yes/no or on/off")


def register_entry_point_plugins(pm: pluggy.PluginManager, name: str | None = None) -> dict[str, Any]:
    """Register the plugins published under the ``vggt_align.plugins`` entry-point group,
    each inside its own guard.

    An entry point may name a module, an instance or a class (registered as a fresh
    instance, so each plugin manager gets its own).  One whose import, instantiation or
    registration fails is logged as a warning naming the entry point and the error, and
    the others are still registered.  A name already registered (or blocked) is skipped.

    :param name: only the entry point of that name.
    :return: entry-point name -> the registered plugin object, in load order.
    """
    loaded: dict[str, Any] = {}
    for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        if (name is not None and ep.name != name) or pm.get_plugin(ep.name) is not None or pm.is_blocked(ep.name):
            continue
        try:
            obj = ep.load()
            if isinstance(obj, type):
                obj = obj()
            pm.register(obj, name=ep.name)
        except Exception as exc:  # noqa: BLE001 - a third-party plugin must never stop the install
            if pm.get_plugin(ep.name) is not None:   # pluggy keeps what it registered before the failure
                pm.unregister(name=ep.name)
            dist = getattr(ep, "dist", None)
            origin = f" (distribution {dist.name} {dist.version})" if dist is not None else ""
            log.warning("entry point %r = %r of group %s%s not loaded (%s: %s); the other plugins are installed",
                        ep.name, ep.value, ENTRY_POINT_GROUP, origin, type(exc).__name__, exc)
            continue
        loaded[ep.name] = obj
    return loaded


def load_entry_point_plugins(pm: pluggy.PluginManager, name: str | None = None) -> int:
    """:func:`register_entry_point_plugins`; the number of plugins registered."""
    return len(register_entry_point_plugins(pm, name=name))


def _sim3_is_finite(value: Any) -> bool:
    fin = getattr(value, "is_finite", None)
    return bool(fin()) if callable(fin) else False


def _is_wrapper(impl: Any) -> bool:
    return bool(getattr(impl, "wrapper", False) or getattr(impl, "hookwrapper", False))


def _explain(validate: Callable[[Any], bool], result: Any) -> str:
    explain = getattr(validate, "explain", None)
    if callable(explain):
        try:
            why = explain(result)
        except Exception as exc:  # noqa: BLE001
            why = f"{type(exc).__name__}: {exc}"
        if why:
            return f"invalid result: {why}"
    return "invalid or non-finite result"


def _call_checked(caller: Any, ledger: Ledger, hook: str, index: int | None, validate: Callable[[Any], bool] | None,
                  plugin: str | None, alone: bool, kwargs: dict) -> tuple[bool, Any]:
    """One pluggy call; ``(ok, result)``.  A failure is logged, counted and gives ``(False, None)``."""
    who = f" in plugin {plugin!r}" if plugin else ""
    keep = "keeping the host's result" if alone else "ignoring that plugin's answer"
    try:
        result = caller(**kwargs)
    except Exception as exc:  # noqa: BLE001 - a plugin must never break the host
        log.warning("%s failed at index %s%s (%s: %s); %s", hook, index, who, type(exc).__name__, exc, keep)
        ledger.record_fallback(hook, index, f"{type(exc).__name__}: {exc}", plugin)
        return False, None
    if result is not None and validate is not None:
        try:
            ok = bool(validate(result))
        except Exception:  # noqa: BLE001
            ok = False
        if not ok:
            reason = _explain(validate, result)
            log.warning("%s returned an %s at index %s%s; %s", hook, reason, index, who, keep)
            ledger.record_fallback(hook, index, reason, plugin)
            return False, None
    return True, result


def call_guarded(pm: pluggy.PluginManager, ledger: Ledger, hook: str, index: int | None, /,
                 validate: Callable[[Any], bool] | None = None, **kwargs: Any) -> Any:
    """Call ``pm.hook.<hook>(**kwargs)``, each plugin inside its own guard; the answer only
    (see :func:`call_guarded_answer`)."""
    return call_guarded_answer(pm, ledger, hook, index, validate=validate, **kwargs)[0]


def call_guarded_answer(pm: pluggy.PluginManager, ledger: Ledger, hook: str, index: int | None, /,
                        validate: Callable[[Any], bool] | None = None, **kwargs: Any) -> tuple[Any, str | None]:
    """Call ``pm.hook.<hook>(**kwargs)``, each plugin inside its own guard: ``(answer, plugin name)``.

    A plugin that raises, or whose answer ``validate`` rejects, is logged as a warning naming
    the hook, the chunk/pair ``index`` and the plugin, and recorded in ``ledger`` (on the
    record of that pair or loop edge); its answer is dropped.  With several plugins each
    implementation is called on its own (wrappers around every call), in pluggy's order, so
    one broken plugin never stops another: a ``firstresult`` hook returns the first valid
    non-None answer and the :func:`plugin_label` of the plugin that gave it, a plain hook the list of the
    answers that did not fail (name None).  ``(None, None)``: keep the host's own result.
    ``KeyboardInterrupt`` and ``SystemExit`` are not caught.
    """
    ledger.record_call(hook)
    caller = getattr(pm.hook, hook)
    impls = [i for i in caller.get_hookimpls() if not _is_wrapper(i)]
    if len(impls) <= 1:
        name = impls[0].plugin_name if impls else None
        result = _call_checked(caller, ledger, hook, index, validate, name, True, kwargs)[1]
        return result, (plugin_label(impls[0].plugin) if impls and result is not None else None)
    spec = getattr(caller, "spec", None)
    firstresult = bool(spec is not None and spec.opts.get("firstresult"))
    try:
        subsets = [(impl, pm.subset_hook_caller(hook, [j.plugin for j in impls if j is not impl]))
                   for impl in reversed(impls)]          # pluggy calls the last-registered first
    except Exception:  # noqa: BLE001 - e.g. an unhashable plugin object: one guard for the whole call
        return _call_checked(caller, ledger, hook, index, validate, None, True, kwargs)[1], None
    answers = []
    for impl, sub in subsets:
        ok, result = _call_checked(sub, ledger, hook, index, validate, impl.plugin_name, False, kwargs)
        if not ok:
            continue
        if firstresult:
            if result is not None:
                return result, plugin_label(impl.plugin)
        else:
            answers.extend(result or [])
    return (None if firstresult else answers), None


def plugin_label(plugin: Any) -> str:
    """A plugin's stable label for the records: its ``plugin_key`` attribute (SGIA: 'sgia'),
    else its class name (a module: its name)."""
    key = getattr(plugin, "plugin_key", None)
    if isinstance(key, str) and key:
        return key
    return plugin.__name__ if isinstance(plugin, types.ModuleType) else type(plugin).__name__


def sim3_problem(value: Any) -> str | None:
    """Why ``value`` is not a usable ``post_irls_alignment`` answer, or None when it is:
    a :class:`~chunk_adapters.core.sim3.Sim3` (anything with ``s``, ``R``, ``t``, ``is_finite``)
    with a finite positive scale, a rotation ``R`` (orthonormal, det +1) and a finite ``t``."""
    if not all(hasattr(value, a) for a in ("s", "R", "t")) or not callable(getattr(value, "is_finite", None)):
        return f"expected a Sim3, got {type(value).__name__}"
    try:
        s = float(value.s)
    except Exception:  # noqa: BLE001
        return f"scale {value.s!r} is not a number"
    if not math.isfinite(s) or s <= 0:
        return f"scale s={s} is not a finite positive number"
    if not _sim3_is_finite(value):
        return "R or t contains NaN/inf"
    R = np.asarray(value.R, dtype=np.float64)
    if not is_rotation(R, atol=1e-4):
        det = float(np.linalg.det(R)) if R.shape == (3, 3) else float("nan")
        return f"R is not a rotation (det={det:.6g})"
    if np.asarray(value.t).shape != (3,):
        return f"t has shape {np.asarray(value.t).shape}, expected (3,)"
    return None


def valid_sim3(value: Any) -> bool:
    """Validator for ``post_irls_alignment`` answers: a finite Sim3 with positive scale and
    a rotation block (see :func:`sim3_problem`)."""
    return sim3_problem(value) is None


valid_sim3.explain = sim3_problem  # type: ignore[attr-defined]


def validator(problem: Callable[[Any], str | None]) -> Callable[[Any], bool]:
    """A validator for :func:`call_guarded` from ``problem(value) -> None | why``: it returns
    True for a usable answer, and ``.explain`` gives the reason of a rejected one."""

    def _check(value: Any) -> bool:
        return problem(value) is None

    _check.explain = problem  # type: ignore[attr-defined]
    return _check


def sim3_list_problem(value: Any, lengths: tuple[int, ...]) -> str | None:
    """Why ``value`` is not a list of valid Sim3 of one of ``lengths``, or None."""
    names = " or ".join(str(n) for n in lengths)
    if not isinstance(value, (list, tuple)):
        return f"expected a list of {names} Sim3, got {type(value).__name__}"
    if len(value) not in lengths:
        return f"expected {names} transforms, got {len(value)}"
    for i, v in enumerate(value):
        why = sim3_problem(v)
        if why:
            return f"entry {i}: {why}"
    return None


def valid_sim3_list(expected_len: int) -> Callable[[Any], bool]:
    """Validator for ``post_sequential_alignment`` answers: a list of ``expected_len`` valid Sim3."""
    return validator(lambda value: sim3_list_problem(value, (int(expected_len),)))


@dataclass
class Attachment:
    """What a pipeline carries while plugins are attached: its plugin manager, the host
    adapter, the :class:`~chunk_adapters.core.records.Ledger` of the run's records, the
    plugins attached explicitly (``plugins``) and those loaded from entry points
    (``entry_point_plugins``: entry-point name -> plugin object)."""

    pipeline: Any
    pm: pluggy.PluginManager
    ledger: Ledger
    adapter: Any = None
    host: str = ""
    plugins: list = field(default_factory=list)
    entry_point_plugins: dict = field(default_factory=dict)

    def guarded(self, hook: str, index: int | None, /, validate: Callable[[Any], bool] | None = None,
                **kwargs: Any) -> Any:
        """:func:`call_guarded` with this attachment's manager and ledger."""
        return call_guarded(self.pm, self.ledger, hook, index, validate=validate, **kwargs)

    def answer(self, hook: str, index: int | None, /, validate: Callable[[Any], bool] | None = None,
               **kwargs: Any) -> tuple[Any, str | None]:
        """:func:`call_guarded_answer` with this attachment's manager and ledger."""
        return call_guarded_answer(self.pm, self.ledger, hook, index, validate=validate, **kwargs)
