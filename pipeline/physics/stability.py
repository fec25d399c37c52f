"""The grasp stability test (D(R,O)-Grasp's protocol) in pybullet, for any hand; the same
protocol in MuJoCo is :mod:`pipeline.physics.mujoco_world` (:func:`make_world` picks the engine,
``filter.simulator``; :func:`schedule`, :func:`free_flight` and :func:`trajectory_result` are the
engine-independent parts of a test).

Protocol (``../shared/reference/stability_protocol.md``; every number is a field of
:class:`Protocol`, the defaults in ``params.yaml`` are D(R,O)'s where they are physical):

1. **World.** Gravity off. The hand's root frame is the simulator's fixed base at the world
   origin (the six virtual root joints are removed: exact, where Isaac holds them with PD), the
   hand loaded as one fixed-base body per branch of its root (exact, and 1.5× faster:
   :func:`pipeline.physics.assets.weld_branches`); the
   object — the objects stage's convex decomposition, mass and inertia from its density — is
   placed at ``inv(T_root)``, i.e. the grasp's relative pose. ``friction`` is the **combined**
   Coulomb coefficient at a hand–object contact (D(R,O)'s 3.0 in Isaac Gym, where PhysX averages
   the two materials' coefficients): Bullet *multiplies* the two bodies' lateral frictions
   (``btManifoldResult::calculateCombinedFriction``, clamped to 10), so every hand link and the
   object get ``sqrt(friction)`` (:func:`body_friction`). No restitution (Bullet multiplies the
   two restitutions: 0 either way), no rolling/spinning friction (Bullet combines those as
   ``r₀·μ₁ + r₁·μ₀``: 0 with both rolling coefficients 0, whatever μ).
2. **Closing.** For each joint, the sign of its motion that moves its links' surface points
   into the object (:func:`pipeline.physics.closing_targets.closing_signs`, geometry only, no per-hand table);
   joints whose motion is mostly tangential (mean cosine below ``closing_min_cos``) have no closing
   direction and are held at the grasp value. The hand starts at ``outer_q = q + open·(opening
   limit − q)`` and is driven (position control, force limit, gains, joint damping) towards
   ``inner_q = q + squeeze·(closing limit − q)``; the target ramps from ``outer_q`` to ``inner_q``
   over ``ramp`` seconds and then stays fixed. Mimic joints are driven as independent joints,
   each to its own target (as D(R,O) and Isaac do).
3. **Grasp phase** ``grasp_time`` s, then ``start`` = object centre of mass.
4. **Pushes**: six blocks of ``push_time`` s in the order +x, +y, +z, −x, −y, −z of the object's
   initial frame (= D(R,O)'s env frame), force ``push_scale × mass`` N re-applied at the centre of
   mass every step, no reset in between.
5. **Result**: displacement ``‖end − start‖`` (stable if ≤ ``max_displacement``), the
   displacement during each push, the largest distance from ``start`` during the push phase, the
   distance from the object's initial position (dataset mode also requires ≤ ``max_drift``), the
   settled joint vector and the root pose re-expressed in the final object frame (what
   CMapDataset_filtered stores).
6. **Penetrating starts are no grasps.** A grasp whose hand starts deeper than
   ``max_penetration`` inside the object (the ``penetration`` column: the deepest hand surface
   sample in the object's SDF at the input pose) is never stable, whatever the engine makes of
   it: pybullet ejects such an object, MuJoCo's soft contacts can hold it squeezed inside the
   pads (a 1.5 cm-deep start passed MuJoCo's test). D(R,O)'s optional depth check uses 5 mm;
   the stability protocol notes say to filter penetration before simulation and log it.

Displacements are of the object's centre of mass (frame independent), in metres.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from pipeline.physics.bodies import ObjectBody, PhysicsHand
from pipeline.physics.engines import SIMULATORS

PUSH_ORDER = ("+x", "+y", "+z", "-x", "-y", "-z")
_PUSH_DIRS = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [-1, 0, 0], [0, -1, 0], [0, 0, -1]],
                      dtype=np.float64)
PROTOCOL_VERSION = 3      # bump when the simulation code changes what a test computes
MAX_COMBINED_FRICTION = 10.0   # Bullet clamps μ₀·μ₁ to this
CLEARANCE_MARGIN = 0.02   # m added to hand reach + object radius (collision margins, safety)
_HAND_GROUP, _OBJECT_GROUP = 1, 2    # pybullet collision filter groups


@dataclass(frozen=True)
class Protocol:
    """Stability-test parameters (``filter.protocol`` in ``params.yaml``). SI units."""

    dt: float = 0.01                  # s per step (D(R,O): 1/100)
    substeps: int = 2                 # physics substeps per step (D(R,O): 2)
    solver_iterations: int = 10       # constraint-solver iterations per substep
    friction: float = 3.0             # combined hand–object Coulomb friction (per body: sqrt)
    grasp_time: float = 1.0           # s, closing phase
    push_time: float = 1.0            # s per push direction
    push_scale: float = 0.5           # push force = push_scale × object mass (N)
    open_fraction: float = 0.25       # outer_q = q + open_fraction · (opening limit − q)
    squeeze_fraction: float = 0.15    # inner_q = q + squeeze_fraction · (closing limit − q)
    ramp: float = 0.5                 # s over which the target moves outer_q → inner_q
    closing_min_cos: float = 0.2      # |mean cos| below this: the joint has no closing direction
    max_torque: float = 1.0           # N·m, motor limit of revolute joints
    max_force: float = 20.0           # N, motor limit of prismatic joints
    position_gain: float = 0.1        # pybullet POSITION_CONTROL positionGain
    velocity_gain: float = 1.0        # pybullet POSITION_CONTROL velocityGain
    joint_damping: float = 0.0        # pybullet jointDamping (explicit: > I/h destabilises light links)
    object_damping: float = 0.0       # linear and angular damping of the object
    max_displacement: float = 0.02    # m, stable if end − start ≤ this
    max_drift: float = 0.05           # m, dataset mode: end − initial ≤ this as well
    max_penetration: float = 0.005    # m, stable only if the input grasp is at most this deep
                                      # inside the object (D(R,O)'s validate_depth threshold)
    early_exit: bool = True           # stop once the object has left the hand's reach for good

    def check(self) -> None:
        """ValueError for values the engine cannot honour (``config_from_params`` reports it)."""
        if not 0.0 <= self.friction <= MAX_COMBINED_FRICTION:
            raise ValueError(f"friction = {self.friction} must lie in [0, "
                             f"{MAX_COMBINED_FRICTION:g}] (Bullet clamps the combined "
                             "coefficient there)")

    def digest(self, simulator: str = "pybullet") -> str:
        """sha256 (16 hex) of every parameter + :data:`PROTOCOL_VERSION` + the engine that runs
        the test and its version (+ the engine's own fixed settings, for MuJoCo), so results of
        different engines never share a resume key or ``protocol_hash``. For pybullet the hash
        is what it was before the engine became a choice."""
        doc = {"protocol": asdict(self), "version": PROTOCOL_VERSION,
               "simulator": simulator_name(simulator)}
        if simulator != "pybullet":
            from pipeline.physics.mujoco_world import engine_settings
            doc["engine"] = engine_settings()
        blob = json.dumps(doc, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


def body_friction(combined: float) -> float:
    """The lateral friction to give each of the two bodies of a contact so that Bullet's
    combined coefficient (their product) is ``combined``."""
    return math.sqrt(combined)


def check_simulator(simulator: str) -> str:
    """``simulator`` if it names an engine of :data:`SIMULATORS`, else ValueError."""
    if simulator not in SIMULATORS:
        raise ValueError(f"unknown simulator {simulator!r}: choose one of "
                         f"{', '.join(SIMULATORS)}")
    return simulator


def simulator_name(simulator: str = "pybullet") -> str:
    """``<engine> <version>`` of the installed wheel, e.g. ``pybullet 3.2.7``, ``mujoco 4.0.0``."""
    from importlib import metadata
    return f"{simulator} {metadata.version(check_simulator(simulator))}"


def make_world(simulator: str, protocol: Protocol, hand: PhysicsHand, obj: ObjectBody,
               object_file: Path):
    """The world of one (hand, object) pair in the engine ``simulator``: a
    :class:`StabilityWorld` (pybullet) or a
    :class:`~pipeline.physics.mujoco_world.MujocoWorld` — the same protocol, the same
    ``test()`` / ``close()``."""
    if check_simulator(simulator) == "mujoco":
        from pipeline.physics.mujoco_world import MujocoWorld
        return MujocoWorld(protocol, hand, obj, object_file)
    return StabilityWorld(protocol, hand, obj, object_file)


# --------------------------------------------------------------------------- simulation


@contextlib.contextmanager
def stdout_to_stderr() -> Iterator[None]:
    """pybullet prints C-level warnings to stdout (file descriptor 1); send them to stderr so
    that the CLI's stdout stays parseable."""
    import sys
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        os.dup2(2, 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


@dataclass(frozen=True)
class TestResult:
    """One simulated grasp. Metres; ``root_settled`` (4, 4) root frame in the final object frame;
    ``q_settled`` (J,) the joint values at the end, canonical order."""

    push_displacement: np.ndarray      # (6,) COM displacement during each push, PUSH_ORDER
    displacement: float                # ‖end − start‖
    max_displacement: float            # max over the push phase of ‖p(t) − start‖
    drift: float                       # ‖end − initial‖
    q_settled: np.ndarray
    root_settled: np.ndarray
    contacts: int                      # hand links touching the object at the end
    exited_at: float | None = None     # s: the early exit (object out of reach for good)


@dataclass(frozen=True)
class Schedule:
    """The protocol's steps: ``n_grasp`` closing steps (the first ``n_ramp`` ramp the target),
    then six pushes of ``n_push`` steps; ``forces`` (total, 3) N in the world per step."""

    n_grasp: int
    n_ramp: int
    n_push: int
    forces: np.ndarray
    push_world: np.ndarray      # (3, 6): each push's force, PUSH_ORDER

    @property
    def total(self) -> int:
        return self.n_grasp + 6 * self.n_push


def schedule(protocol: Protocol, object_pose: np.ndarray, mass: float) -> Schedule:
    """Steps and push forces of one test (pushes along the object's initial frame)."""
    pr = protocol
    n_grasp = round(pr.grasp_time / pr.dt)
    n_ramp = max(1, round(pr.ramp / pr.dt))
    n_push = round(pr.push_time / pr.dt)
    push_world = object_pose[:3, :3] @ _PUSH_DIRS.T * (pr.push_scale * mass)  # (3, 6)
    forces = np.zeros((n_grasp + 6 * n_push, 3))
    for k in range(6):
        forces[n_grasp + k * n_push:n_grasp + (k + 1) * n_push] = push_world[:, k]
    return Schedule(n_grasp, n_ramp, n_push, forces, push_world)


def free_flight(x0: np.ndarray, v0: np.ndarray, forces: np.ndarray, mass: float, dt: float,
                substeps: int) -> tuple[np.ndarray, np.ndarray]:
    """A free body's COM under ``forces`` (S, 3) N per remaining step and no contact, stepped
    as both engines step it (semi-implicit Euler per substep, no damping, force at the COM):
    (every substep's position (S·substeps, 3), every step's end position (S, 3))."""
    h = dt / substeps
    acc = np.repeat(forces / mass, substeps, axis=0)
    v = v0 + np.cumsum(acc * h, axis=0)
    x = x0 + np.cumsum(v * h, axis=0)
    return x, x[substeps - 1::substeps]


def trajectory_result(traj: np.ndarray, sched: Schedule, q_end: np.ndarray,
                      T_obj: np.ndarray, contacts: int, exited_at: float | None) -> TestResult:
    """The :class:`TestResult` of a COM trajectory ``traj`` (total + 1, 3) (before step 0 and
    after every step), the joints ``q_end`` and object pose ``T_obj`` (object frame in the
    world) at the end."""
    start = traj[sched.n_grasp]
    ends = traj[sched.n_grasp + sched.n_push * np.arange(7)]
    disp = np.linalg.norm(np.diff(ends, axis=0), axis=1)
    end = traj[-1]
    max_d = float(np.linalg.norm(traj[sched.n_grasp:] - start, axis=1).max())
    return TestResult(disp, float(np.linalg.norm(end - start)), max_d,
                      float(np.linalg.norm(end - traj[0])), q_end,
                      np.linalg.inv(T_obj), contacts, exited_at)


def _quat_xyzw(R: np.ndarray) -> list[float]:
    from scipy.spatial.transform import Rotation
    return Rotation.from_matrix(R).as_quat().tolist()


def _matrix(quat_xyzw) -> np.ndarray:
    from scipy.spatial.transform import Rotation
    return Rotation.from_quat(quat_xyzw).as_matrix()


class StabilityWorld:
    """One pybullet world (``p.DIRECT``) holding one hand (``bodies``: its pybullet bodies, one
    per branch; ``joints``: (body, joint index) per canonical joint) and one object; reused for
    every grasp of that pair (joints reset, the object body re-created; never reloaded)."""

    def __init__(self, protocol: Protocol, hand: PhysicsHand, obj: ObjectBody,
                 object_file: Path) -> None:
        import pybullet as p
        import pybullet_utils.bullet_client as bc

        self.p = p
        self.protocol = protocol
        with stdout_to_stderr():
            self.client = bc.BulletClient(connection_mode=p.DIRECT)
            c = self.client
            c.setGravity(0, 0, 0)
            # pybullet's own substeps keep an external force for every substep of a step
            # (measured: identical to stepping dt/substeps by hand and re-applying it)
            c.setPhysicsEngineParameter(fixedTimeStep=protocol.dt,
                                        numSubSteps=protocol.substeps,
                                        numSolverIterations=protocol.solver_iterations,
                                        deterministicOverlappingPairs=1)
            flags = p.URDF_USE_INERTIA_FROM_FILE | p.URDF_MERGE_FIXED_LINKS \
                | p.URDF_IGNORE_VISUAL_SHAPES
            self.bodies = [c.loadURDF(str(f), useFixedBase=True, flags=flags)
                           for f in (hand.bodies or (hand.urdf,))]
        index = {}
        for b in self.bodies:
            for i in range(c.getNumJoints(b)):
                info = c.getJointInfo(b, i)
                index[info[1].decode()] = (b, i, info[2])
        missing = [n for n in hand.joint_names if n not in index]
        if missing:
            raise RuntimeError(f"pybullet did not load joints {missing} of {hand.urdf}")
        self.joints = [index[n][:2] for n in hand.joint_names]     # (body, joint index)
        prismatic = np.array([index[n][2] == p.JOINT_PRISMATIC for n in hand.joint_names])
        forces = np.where(prismatic, protocol.max_force, protocol.max_torque)
        # per body: its joint indices, their positions in the canonical order, and the motor
        # arguments (force limits, gains) for setJointMotorControlArray
        self.groups = []
        for b in self.bodies:
            pos = [k for k, (bk, _) in enumerate(self.joints) if bk == b]
            if pos:
                self.groups.append((b, [self.joints[k][1] for k in pos], np.array(pos),
                                    dict(forces=forces[pos].tolist(),
                                         positionGains=[protocol.position_gain] * len(pos),
                                         velocityGains=[protocol.velocity_gain] * len(pos))))
        for b in self.bodies:
            for li in range(-1, c.getNumJoints(b)):
                c.changeDynamics(b, li, lateralFriction=body_friction(protocol.friction),
                                 spinningFriction=0.0, rollingFriction=0.0, restitution=0.0)
                # hand bodies touch the object only, never each other (no self-collision)
                c.setCollisionFilterGroupMask(b, li, _HAND_GROUP, _OBJECT_GROUP)
        for b, j in self.joints:
            c.changeDynamics(b, j, jointDamping=protocol.joint_damping)
        # the object: one rigid body from the convex parts, base frame = object frame
        with stdout_to_stderr():
            shapes = c.createCollisionShape(p.GEOM_MESH, fileName=str(object_file))
        self.inertial = np.eye(4)
        self.inertial[:3, :3] = obj.inertia_rotation
        self.inertial[:3, 3] = obj.com
        self._object_args = dict(baseMass=obj.mass, baseCollisionShapeIndex=shapes,
                                 baseInertialFramePosition=obj.com.tolist(),
                                 baseInertialFrameOrientation=_quat_xyzw(obj.inertia_rotation))
        self._object_dynamics = dict(lateralFriction=body_friction(protocol.friction),
                                     spinningFriction=0.0,
                                     rollingFriction=0.0, restitution=0.0,
                                     linearDamping=protocol.object_damping,
                                     angularDamping=protocol.object_damping,
                                     localInertiaDiagonal=obj.inertia_diagonal.tolist())
        self.object = self._new_object()
        self.mass = obj.mass
        # beyond this distance of its COM from the root, the object cannot touch the hand
        self.clearance = hand.reach + obj.radius + CLEARANCE_MARGIN

    def _new_object(self) -> int:
        c = self.client
        body = c.createMultiBody(**self._object_args)
        c.setCollisionFilterGroupMask(body, -1, _OBJECT_GROUP, _HAND_GROUP)
        c.changeDynamics(body, -1, **self._object_dynamics)
        return body

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.client.disconnect()

    def _object_pose(self) -> np.ndarray:
        """(4, 4) object-frame pose in the world (= the hand's root frame)."""
        pos, orn = self.client.getBasePositionAndOrientation(self.object)
        T = np.eye(4)
        T[:3, :3] = _matrix(orn)
        T[:3, 3] = pos
        return T @ np.linalg.inv(self.inertial)

    def test(self, q_start: np.ndarray, q_target: np.ndarray, object_pose: np.ndarray
             ) -> TestResult:
        """Simulate one grasp.

        Args:
            q_start, q_target: (J,) outer_q / inner_q, canonical joint order.
            object_pose: (4, 4) the object frame in the hand's root frame (= inv(T_root)).

        With ``protocol.early_exit`` the simulation stops once the object is out of the
        hand's reach with a free flight that never comes back into it (checked by integrating
        that flight exactly as the engine does: semi-implicit Euler per substep, no damping,
        forces at the centre of mass); the displacements are then those of that flight and
        ``q_settled`` / ``root_settled`` are taken at the moment of the exit.
        """
        c, p, pr = self.client, self.p, self.protocol
        cid = c._client
        # a fresh object body: pybullet keeps contact manifolds (points, warm-start impulses)
        # across restoreState, which made a test depend on the grasps run before it; removing
        # the body drops them, so every test starts from the same engine state
        c.removeBody(self.object)
        self.object = self._new_object()
        for (b, j), v in zip(self.joints, q_start):
            c.resetJointState(b, j, float(v), 0.0)
        W = object_pose @ self.inertial                       # COM frame in the world
        c.resetBasePositionAndOrientation(self.object, W[:3, 3].tolist(), _quat_xyzw(W[:3, :3]))
        c.resetBaseVelocity(self.object, [0, 0, 0], [0, 0, 0])
        sched = schedule(pr, object_pose, self.mass)
        n_grasp, n_ramp, n_push, total = sched.n_grasp, sched.n_ramp, sched.n_push, sched.total
        forces = sched.forces
        q_start = np.asarray(q_start, dtype=np.float64)
        q_target = np.asarray(q_target, dtype=np.float64)
        force_lists = [sched.push_world[:, k].tolist() for k in range(6)]
        # the hot loop calls pybullet directly (BulletClient adds a partial() per call)
        step, get_pose = p.stepSimulation, p.getBasePositionAndOrientation
        push, world_frame, obj = p.applyExternalForce, p.WORLD_FRAME, self.object
        early = pr.early_exit and pr.object_damping == 0.0
        clear2 = (self.clearance) ** 2
        initial = get_pose(obj, physicsClientId=cid)[0]
        traj = np.empty((total + 1, 3))             # COM before step 0 and after every step
        traj[0] = initial
        exited_at = None
        for i in range(total):
            if i < n_ramp:
                a = (i + 1) / n_ramp
                target = q_start + a * (q_target - q_start)
                for body, idx, pos, motor in self.groups:
                    p.setJointMotorControlArray(body, idx, p.POSITION_CONTROL,
                                                targetPositions=target[pos].tolist(),
                                                physicsClientId=cid, **motor)
            if i >= n_grasp:
                pos = traj[i]
                push(obj, -1, force_lists[(i - n_grasp) // n_push], pos.tolist(), world_frame,
                     physicsClientId=cid)
            step(physicsClientId=cid)
            pos = get_pose(obj, physicsClientId=cid)[0]
            traj[i + 1] = pos
            if early and i + 1 < total and pos[0] ** 2 + pos[1] ** 2 + pos[2] ** 2 > clear2:
                vel = p.getBaseVelocity(obj, physicsClientId=cid)[0]
                flight = free_flight(np.array(pos), np.array(vel), forces[i + 1:], self.mass,
                                     pr.dt, pr.substeps)
                if np.einsum("ij,ij->i", flight[0], flight[0]).min() > clear2:
                    traj[i + 2:] = flight[1]
                    exited_at = (i + 1) * pr.dt
                    break
        q_end = np.empty(len(self.joints))
        for body, idx, pos, _ in self.groups:
            q_end[pos] = [s[0] for s in c.getJointStates(body, idx)]
        T_obj = self._object_pose()
        contacts = {(b, pt[3]) for b in self.bodies for pt in c.getContactPoints(b, self.object)}
        return trajectory_result(traj, sched, q_end, T_obj, len(contacts), exited_at)
