"""Harnesses that run the real hosts' unmodified code (a checkout outside this project) on the
simulator's chunk predictions, with and without this project's plugins installed."""
