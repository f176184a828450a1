"""SGIA's scale solves: the pairwise rule, the chain (global), loops, online, the loop gate."""
