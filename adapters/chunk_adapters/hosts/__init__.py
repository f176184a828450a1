"""Adapters that patch real hosts (VGGT-Long, SwiftVGGT) at their seams, and the registry that picks one."""
