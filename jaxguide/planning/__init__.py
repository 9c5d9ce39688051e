"""Graph path planning over voxels (Sect. 3.3.4-3.3.6)."""
