"""The contract both sides import: hook specs, Sim3, ChunkPrediction/Overlap, chunking, guards, defaults."""
