"""Grasp files: the grasps store (Parquet), CMap-era import/export, grasp tables."""
