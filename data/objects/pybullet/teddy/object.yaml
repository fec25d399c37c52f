# mesh shipped in the installed pybullet_data package, referenced (not copied)
mesh: pybullet_data:teddy2_VHACD_CHs.obj
scale: 0.1
