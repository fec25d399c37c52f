"""Pure geometry over arrays: rotations, farthest-point sampling, winding numbers."""
