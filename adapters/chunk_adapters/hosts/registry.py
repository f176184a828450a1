"""Which host adapter a pipeline gets, and the per-pipeline attachments.

The first plugin attached to a pipeline creates its plugin manager, installs the host adapter
and loads the ``vggt_align.plugins`` entry-point plugins; the last detach removes them all and
leaves the host object as it was.  Nothing is stored on the host object (the registry is keyed
by its identity).  The built-in adapters (DA3-Streaming, VGGT-Long, SwiftVGGT) are listed
first; third-party host adapters join through :func:`register_adapter_factory`.
"""

from __future__ import annotations

import logging
import types
from typing import Any, Callable

from chunk_adapters.core.guards import (Attachment, entry_points_enabled, make_plugin_manager,
                                        register_entry_point_plugins)
from chunk_adapters.core.records import Ledger
from chunk_adapters.hosts import da3_streaming, swiftvggt, vggt_long

log = logging.getLogger(__name__)

__all__ = [
    "attach",
    "detach",
    "get_attachment",
    "select_adapter",
    "register_adapter_factory",
    "AlreadyInstalledError",
]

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
    reasons = []
    for name, factory, missing in _ADAPTER_FACTORIES:
        why = missing(pipeline)
        if why is None:
            return name, factory
        reasons.append(f"not a {name} pipeline ({why})")
    raise TypeError(f"unsupported pipeline object of type {type(pipeline).__name__}: " + "; ".join(reasons))


class AlreadyInstalledError(RuntimeError):
    """A second plugin of the same class was attached to one pipeline."""


def attach(pipeline: Any, plugin: Any, name: str | None = None, entry_points: bool | None = None) -> Attachment:
    """Register ``plugin`` for ``pipeline``, installing the host adapter on first use.

    The first attach also registers the ``vggt_align.plugins`` entry-point plugins, each in
    its own guard (a broken one is a warning, never a failed install), listed in
    ``Attachment.entry_point_plugins``; plugins attached explicitly are asked before them.
    Attaching the same plugin object twice is a no-op (never double-applied).  A second,
    different object of the same class is refused (two SGIA or two TTA plugins on one
    pipeline would both act), unless the class sets ``allow_multiple = True``.

    :param entry_points: load the entry-point plugins on the first attach; None: unless the
        environment sets ``VGGT_ALIGN_NO_ENTRY_POINTS=1``.  Ignored on later attaches.

    Raises:
        TypeError: when ``pipeline`` is not a supported host (the message names the
            missing attribute).
        AlreadyInstalledError: another plugin of the same class is attached already.
        ValueError: ``VGGT_ALIGN_NO_ENTRY_POINTS`` holds an unreadable value.
    """
    att = get_attachment(pipeline)
    if att is None:
        load = entry_points_enabled(entry_points)
        host, factory = select_adapter(pipeline)
        att = Attachment(pipeline=pipeline, pm=make_plugin_manager(), ledger=Ledger(), host=host)
        att.adapter = factory(pipeline, att)
        att.adapter.install()
        _ATTACHMENTS[id(pipeline)] = att
        if load:
            att.entry_point_plugins = register_entry_point_plugins(att.pm)
    if any(p is plugin for p in att.plugins):
        return att
    if not getattr(plugin, "allow_multiple", False):
        same = [p for p in att.plugins if type(p) is type(plugin) and not isinstance(p, type)]
        if same:
            raise AlreadyInstalledError(
                f"a {type(plugin).__name__} is already installed on this {att.host} pipeline; call .uninstall() on "
                f"it before installing another (two would both act on every chunk/pair)")
    att.pm.register(plugin, name=name or _default_name(plugin))
    att.plugins.append(plugin)
    return att


def _default_name(plugin: Any) -> str:
    """A readable unique plugin name for the logs: ``ClassName@<id>`` (a module: its name)."""
    if isinstance(plugin, types.ModuleType):
        return f"{plugin.__name__}@{id(plugin):x}"
    return f"{type(plugin).__name__}@{id(plugin):x}"


def detach(pipeline: Any, plugin: Any) -> None:
    """Unregister ``plugin``; the last detach uninstalls the adapter and restores the host."""
    att = get_attachment(pipeline)
    if att is None or not any(p is plugin for p in att.plugins):
        return
    att.plugins = [p for p in att.plugins if p is not plugin]
    if att.pm.is_registered(plugin):
        att.pm.unregister(plugin)
    if not att.plugins:
        for loaded in att.entry_point_plugins.values():
            if att.pm.is_registered(loaded):
                att.pm.unregister(loaded)
        att.entry_point_plugins = {}
        try:
            att.adapter.uninstall()
        finally:
            _ATTACHMENTS.pop(id(pipeline), None)


for _host in (da3_streaming, vggt_long, swiftvggt):  # DA3-Streaming first: it also looks like VGGT-Long
    register_adapter_factory(_host.HOST_NAME, _host.ADAPTER, _host.missing_attribute)
