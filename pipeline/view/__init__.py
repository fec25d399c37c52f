"""The grasp viewer: scenes of grasps files and prior samples (``scene``, ``records``,
``assets``) and their viser server (``server``, imported only by ``somo-data view``)."""
