# mesh shipped in the installed pybullet_data package, referenced (not copied)
mesh: pybullet_data:objects/mug.obj
scale: 1.0
