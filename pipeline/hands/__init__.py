"""A robot hand from its URDF: parsing, meshes, links, kinematics, closing directions, prior, hands store."""
