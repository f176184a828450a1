"""Entry-point object for the ``vggt_align.plugins`` group.

pluggy's ``load_setuptools_entrypoints`` registers the loaded object itself, so the
entry point names a plugin *instance* (default config): ``sgia_plugin.entry:plugin``.
Code that wants its own configuration should use :func:`sgia_plugin.install` instead.
"""

from .plugin import SGIAPlugin

plugin = SGIAPlugin()

__all__ = ["plugin"]
