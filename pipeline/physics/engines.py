"""The stability test's physics engines by name (``filter.simulator``, ``--simulator``), in a
module that imports neither, so that a command's options can name them."""

from __future__ import annotations

SIMULATORS = ("pybullet", "mujoco")    # the choices of :func:`pipeline.physics.stability.make_world`
