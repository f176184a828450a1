"""Dense outputs and metrics: the hosts' point clouds (realign), seam consistency, and
Accuracy / Completeness / Chamfer against a ground-truth cloud (eval).  See docs/dense.md."""
