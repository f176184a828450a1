"""User tools of the distribution: realign cached chunks, evaluate trajectories, plots,
point clouds, the demo and the ``vggt-align`` command line."""

from chunk_adapters import __version__

__all__ = ["__version__"]
