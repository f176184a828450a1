"""SGIA's geometry: ground candidates, plane fits, per-frame planes, the invariants."""
