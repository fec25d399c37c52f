# mesh shipped in the installed pybullet_data package, referenced (not copied)
mesh: pybullet_data:soccerball.obj
scale: 0.08
