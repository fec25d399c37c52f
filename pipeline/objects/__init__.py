"""Objects: folders, meshes, surface samples, SDF grids, convex decomposition, objects store."""
