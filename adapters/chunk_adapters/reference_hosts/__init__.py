"""Minimal in-tree VGGT-Long-style and SwiftVGGT-style loops with the hosts' names, order and file formats."""
