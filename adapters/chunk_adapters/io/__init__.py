"""File input and output: atomic writes, pose files (KITTI 12 / VGGT-Long 16 numbers, TUM), chunk files."""
