"""Plugin managers attached to host pipelines, entry-point loading, guarded hook calls.

A pipeline (a host object) gets one :class:`pluggy.PluginManager` and one host adapter
the first time a plugin is attached to it; both go away when the last plugin detaches,
leaving the host object exactly as it was.  Nothing is stored on the host object
itself: the registry is keyed by the object's identity.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import pluggy

from . import hookspecs
from .hookspecs import ENTRY_POINT_GROUP, PROJECT_NAME

log = logging.getLogger(__name__)

__all__ = [
    "make_plugin_manager",
    "load_entry_point_plugins",
    "attach",
    "detach",
    "get_attachment",
    "Attachment",
    "HookStats",
    "register_adapter_factory",
    "AlreadyInstalledError",
]


def make_plugin_manager() -> pluggy.PluginManager:
    """A fresh manager with this distribution's hook specs."""
    pm = pluggy.PluginManager(PROJECT_NAME)
    pm.add_hookspecs(hookspecs)
    return pm


def load_entry_point_plugins(pm: pluggy.PluginManager, name: str | None = None) -> int:
    """Register plugins published under the ``vggt_align.plugins`` entry-point group.

    :param name: only load the entry point of that name.
    :return: the number of plugins loaded.
    """
    return pm.load_setuptools_entrypoints(ENTRY_POINT_GROUP, name=name)


@dataclass
class HookStats:
    """Counts of hook calls and of the fallbacks to the host's own result."""

    calls: dict[str, int] = field(default_factory=dict)
    fallbacks: dict[str, int] = field(default_factory=dict)
    events: list[dict] = field(default_factory=list)

    def record_call(self, hook: str) -> None:
        self.calls[hook] = self.calls.get(hook, 0) + 1

    def record_fallback(self, hook: str, index: int | None, reason: str) -> None:
        self.fallbacks[hook] = self.fallbacks.get(hook, 0) + 1
        self.events.append({"hook": hook, "index": index, "reason": reason})

    def summary(self) -> str:
        parts = [f"{h}: {n} calls, {self.fallbacks.get(h, 0)} fallbacks" for h, n in sorted(self.calls.items())]
        return "; ".join(parts) if parts else "no hook calls"


def _sim3_is_finite(value: Any) -> bool:
    fin = getattr(value, "is_finite", None)
    return bool(fin()) if callable(fin) else False


def call_guarded(pm: pluggy.PluginManager, stats: HookStats, hook: str, index: int | None,
                 validate: Callable[[Any], bool] | None = None, **kwargs: Any) -> Any:
    """Call ``pm.hook.<hook>(**kwargs)``; on an exception or an invalid answer return None.

    A failure is logged as a warning naming the hook and the chunk/pair ``index``, and
    counted in ``stats``; the caller then keeps the host's own result.
    """
    stats.record_call(hook)
    try:
        result = getattr(pm.hook, hook)(**kwargs)
    except Exception as exc:  # noqa: BLE001 - a plugin must never break the host
        log.warning("%s failed at index %s (%s: %s); keeping the host's result",
                    hook, index, type(exc).__name__, exc)
        stats.record_fallback(hook, index, f"{type(exc).__name__}: {exc}")
        return None
    if result is not None and validate is not None:
        ok = False
        try:
            ok = bool(validate(result))
        except Exception:  # noqa: BLE001
            ok = False
        if not ok:
            log.warning("%s returned an invalid or non-finite result at index %s; keeping the host's result",
                        hook, index)
            stats.record_fallback(hook, index, "invalid or non-finite result")
            return None
    return result


def valid_sim3(value: Any) -> bool:
    """Validator for ``post_irls_alignment`` answers: a finite Sim3 with positive scale."""
    return _sim3_is_finite(value) and value.s > 0 and math.isfinite(value.s)


def valid_sim3_list(expected_len: int) -> Callable[[Any], bool]:
    def _check(value: Any) -> bool:
        return isinstance(value, (list, tuple)) and len(value) == expected_len and all(valid_sim3(v) for v in value)
    return _check


# --------------------------------------------------------------------------- adapters
# An adapter factory takes a pipeline and returns an adapter object (with install(),
# uninstall()) or raises TypeError naming what is missing.  Factories are tried in
# registration order; the first that accepts the pipeline wins.
_ADAPTER_FACTORIES: list[tuple[str, Callable[[Any], Any], Callable[[Any], str | None]]] = []


def register_adapter_factory(name: str, factory: Callable[..., Any], missing: Callable[[Any], str | None]) -> None:
    """Register a host adapter.

    :param name: the host's name, for messages.
    :param factory: ``factory(pipeline, attachment) -> adapter``.
    :param missing: ``missing(pipeline) -> None`` when the pipeline looks like this host,
        else a text naming the first missing attribute.
    """
    if all(n != name for n, _, _ in _ADAPTER_FACTORIES):
        _ADAPTER_FACTORIES.append((name, factory, missing))


def _ensure_adapters_registered() -> None:
    # Importing the adapter modules registers their factories.
    from . import vggt_long_adapter  # noqa: F401
    try:
        from . import swiftvggt_adapter  # noqa: F401
    except ImportError:  # pragma: no cover - optional module
        pass


@dataclass
class Attachment:
    """What a pipeline carries while plugins are attached: manager, adapter, stats."""

    pipeline: Any
    pm: pluggy.PluginManager
    stats: HookStats
    adapter: Any = None
    host: str = ""
    plugins: list = field(default_factory=list)

    def guarded(self, hook: str, index: int | None, validate: Callable[[Any], bool] | None = None,
                **kwargs: Any) -> Any:
        return call_guarded(self.pm, self.stats, hook, index, validate=validate, **kwargs)


_ATTACHMENTS: dict[int, Attachment] = {}


def get_attachment(pipeline: Any) -> Attachment | None:
    """The attachment of ``pipeline``, or None when no plugin is attached."""
    att = _ATTACHMENTS.get(id(pipeline))
    return att if att is not None and att.pipeline is pipeline else None


def select_adapter(pipeline: Any) -> tuple[str, Callable[..., Any]]:
    """Pick the adapter factory for ``pipeline`` by duck typing.

    Raises:
        TypeError: naming, for each supported host, the attribute the object lacks.
    """
    _ensure_adapters_registered()
    reasons = []
    for name, factory, missing in _ADAPTER_FACTORIES:
        why = missing(pipeline)
        if why is None:
            return name, factory
        reasons.append(f"not a {name} pipeline ({why})")
    raise TypeError(f"unsupported pipeline object of type {type(pipeline).__name__}: " + "; ".join(reasons))


class AlreadyInstalledError(RuntimeError):
    """A second plugin of the same class was attached to one pipeline."""


def attach(pipeline: Any, plugin: Any, name: str | None = None) -> Attachment:
    """Register ``plugin`` for ``pipeline``, installing the host adapter on first use.

    Attaching the same plugin object twice is a no-op (never double-applied).  A second,
    different object of the same class is refused (two SGIA or two TTA plugins on one
    pipeline would both act), unless the class sets ``allow_multiple = True``.

    Raises:
        TypeError: when ``pipeline`` is not a supported host (the message names the
            missing attribute).
        AlreadyInstalledError: another plugin of the same class is attached already.
    """
    att = get_attachment(pipeline)
    if att is None:
        host, factory = select_adapter(pipeline)
        att = Attachment(pipeline=pipeline, pm=make_plugin_manager(), stats=HookStats(), host=host)
        att.adapter = factory(pipeline, att)
        att.adapter.install()
        _ATTACHMENTS[id(pipeline)] = att
    if any(p is plugin for p in att.plugins):
        return att
    if not getattr(plugin, "allow_multiple", False):
        same = [p for p in att.plugins if type(p) is type(plugin) and not isinstance(p, type)]
        if same:
            raise AlreadyInstalledError(
                f"a {type(plugin).__name__} is already installed on this {att.host} pipeline; call .uninstall() on "
                f"it before installing another (two would both act on every chunk/pair)")
    att.pm.register(plugin, name=name)
    att.plugins.append(plugin)
    return att


def detach(pipeline: Any, plugin: Any) -> None:
    """Unregister ``plugin``; the last detach uninstalls the adapter and restores the host."""
    att = get_attachment(pipeline)
    if att is None or not any(p is plugin for p in att.plugins):
        return
    att.plugins = [p for p in att.plugins if p is not plugin]
    if att.pm.is_registered(plugin):
        att.pm.unregister(plugin)
    if not att.plugins:
        try:
            att.adapter.uninstall()
        finally:
            _ATTACHMENTS.pop(id(pipeline), None)


def finite_array(x: Any) -> bool:
    return bool(np.all(np.isfinite(np.asarray(x, dtype=np.float64))))
