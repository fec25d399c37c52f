# mesh shipped in the installed pybullet_data package, referenced (not copied)
mesh: pybullet_data:duck.obj
scale: 0.05
