"""Hopper, Walker2d and HalfCheetah as the paper's authors defined them.

The paper (arXiv 2412.20537, Sec. 5 and appendix) ran its own definitions of these tasks on
Brax 0.0.12 in position-based-dynamics mode ("pbd"): their vendored ``brax/envs/hopper.py``,
``walker2d.py`` and ``halfcheetah.py`` in the authors' public code. Brax 0.14's envs of the same
names are other tasks (Hopper dt 0.008, termination on angle and state range, Walker2d z in
(0.8, 2.0)). Here each task is the authors' definition -- timestep and substeps, masses and
inertias, actuator strengths, joint damping, friction, reward, termination, observation and reset
noise (:data:`TASKS`) -- applied to the MJCF body of Brax 0.14's asset of the same robot, whose
bodies, capsule sizes, joint offsets and joint limits were converted from those same Brax v1
systems. :func:`deviations` lists what still differs; the Environments page prints it.

The simulator (``backend``) is Brax's ``positional`` pipeline by default, the successor of the
pbd mode the authors ran (the measurement that chose it: ``benchmarks/locomotion.py``).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp


@dataclass(frozen=True)
class Task:
    """One locomotion task: the authors' Brax v1 definition, field by field."""

    asset: str  # Brax 0.14's MJCF of the same robot (its bodies and joints)
    dt: float  # seconds of one simulator step (Brax v1 ``dt``)
    substeps: int  # integration substeps per simulator step (Brax v1 ``substeps``)
    masses: tuple[float, ...]  # per body, torso first (kg)
    inertia: tuple[float, ...]  # per body, spherical (Brax v1 ``inertia {x y z}``, all equal)
    strength: tuple[float, ...]  # actuator strength: torque = strength * action
    joint_damping: float  # Brax v1 joint ``angular_damping``
    friction: float  # Brax v1 ``friction`` (one value for every contact)
    vel_damping: float  # Brax v1 ``velocity_damping``
    ang_damping: float  # Brax v1 ``angular_damping``
    reset_noise: float  # U(-noise, noise) on joint angles and joint velocities at reset
    healthy_z: tuple[float, float] | None  # torso heights outside this range end the episode
    forward: str  # "com": centre-of-mass x-velocity; "torso": torso x-velocity
    healthy_reward: float
    ctrl_cost: float  # reward -= ctrl_cost * |a|^2
    torque_sign: float  # the authors' Hopper and Walker2d apply -action ("reverse torque")
    observe_angular_velocity: bool  # HalfCheetah's observation has the torso's angular velocity
    floorless: tuple[str, ...] = ()  # geoms kept off the floor, against the authors' config (deviations())


_HOPPER_MASSES = (3.6651914, 4.0578904, 2.7813568, 5.3155746)
_WALKER_LEG = (4.0578904, 2.7813568, 3.1667254)

TASKS: dict[str, Task] = {
    "hopper": Task(
        "hopper.xml", dt=0.02, substeps=4, masses=_HOPPER_MASSES, inertia=(1.0,) * 4,
        strength=(200.0,) * 3, joint_damping=20.0, friction=0.94868329805, vel_damping=1.0,
        ang_damping=-0.05, reset_noise=0.005, healthy_z=(0.7, math.inf), forward="com",
        healthy_reward=1.0, ctrl_cost=1e-3, torque_sign=-1.0, observe_angular_velocity=False),
    "walker2d": Task(
        "walker2d.xml", dt=0.02, substeps=4, masses=(3.6651914,) + _WALKER_LEG * 2, inertia=(1.0,) * 7,
        strength=(100.0,) * 6, joint_damping=20.0, friction=0.94868329805, vel_damping=1.0,
        ang_damping=-0.05, reset_noise=0.005, healthy_z=(0.7, 2.0), forward="com",
        healthy_reward=1.0, ctrl_cost=1e-3, torque_sign=-1.0, observe_angular_velocity=False),
    "halfcheetah": Task(
        "half_cheetah.xml", dt=0.05, substeps=16,
        masses=(9.457332611083984, 2.335526943206787, 2.402003049850464, 1.6574708223342896,
                2.1759843826293945, 1.8170133829116821, 1.3383854627609253),
        inertia=(0.9447969794273376, 0.029636280611157417, 0.032029107213020325, 0.0117056118324399,
                 0.024391336366534233, 0.014954624697566032, 0.006711110472679138),
        strength=(120.0, 90.0, 60.0, 120.0, 60.0, 30.0), joint_damping=0.0, friction=0.77459666924,
        vel_damping=0.0, ang_damping=-0.009999999776482582, reset_noise=0.1, healthy_z=None,
        forward="torso", healthy_reward=0.0, ctrl_cost=0.1, torque_sign=1.0, observe_angular_velocity=True,
        floorless=("head",)),
}

BACKENDS = ("positional", "spring", "generalized")


def deviations(name: str) -> list[str]:
    """What still differs from the authors' task, and why (the Environments page's table)."""
    common = [
        "simulator: Brax 0.14's pipeline, not Brax 0.0.12's pbd solver (its successor is `positional`); "
        "the pipeline's own solver constants (constraint stiffness, Baumgarte factor, mass scaling) are "
        "those of Brax 0.14's asset",
        "bodies: the capsules, joint frames and limits of Brax 0.14's asset, which Brax's authors converted "
        "from the same Brax v1 systems (Hopper's thigh and leg offsets checked against the authors' config); "
        "each body's centre of mass is put at its body frame, as Brax v1 had it at the body's origin",
    ]
    if name == "halfcheetah":
        common.append("no contact between the two feet (the authors' config has `bfoot`-`ffoot`; "
                      "Brax 0.14's MJCF filter is per geom type, not per pair)")
        common.append("the head's capsule does not touch the floor (the authors' torso collides with both of "
                      "its capsules): with both against the floor, `positional`'s contacts throw the torso past "
                      "45 m/s under a random policy; without the head's, no body passes 20 m/s, as in Brax 0.14's "
                      "own HalfCheetah (tests/test_locomotion.py)")
    return common


def _xml(task: Task) -> str:
    """The asset's MJCF with every body geom colliding with the floor and the authors' friction."""
    import brax

    root = ET.parse(Path(brax.__file__).parent / "envs" / "assets" / task.asset).getroot()
    for compiler in root.iter("compiler"):  # the masses are the task's (MuJoCo deprecates this one)
        compiler.attrib.pop("settotalmass", None)
    for geom in root.iter("geom"):
        if geom.get("name") != "floor" and geom.get("type") != "plane":
            geom.set("contype", "0" if geom.get("name") in task.floorless else "1")
            geom.set("conaffinity", "0")
        else:
            geom.set("conaffinity", "1")
        geom.set("friction", f"{task.friction} 0.005 0.0001")
    return ET.tostring(root, encoding="unicode")


def _make_class():
    # Brax is imported lazily: `import brax.envs` is slow and prints to stdout.
    from brax.envs.base import PipelineEnv, State
    from brax.io import mjcf

    class AuthorsLocomotion(PipelineEnv):
        """An authors' locomotion task as a Brax ``PipelineEnv`` (so ``BraxEnv`` wraps it)."""

        def __init__(self, name: str, backend: str = "positional"):
            if name not in TASKS:
                raise ValueError(f"locomotion task {name!r} is not known; allowed: {', '.join(TASKS)}")
            if backend not in BACKENDS:
                raise ValueError(f"backend {backend!r} is not supported for {name}; allowed: {', '.join(BACKENDS)}")
            task = self.task = TASKS[name]
            sys = mjcf.loads(_xml(task))
            n = sys.num_links()
            if len(task.masses) != n or len(task.strength) != sys.act_size():
                raise ValueError(f"{name}: the task lists {len(task.masses)} bodies and {len(task.strength)} "
                                 f"actuators, the asset has {n} and {sys.act_size()}")
            inertia = sys.link.inertia.replace(
                mass=jnp.asarray(task.masses, jnp.float32),
                i=jnp.asarray(task.inertia, jnp.float32)[:, None, None] * jnp.eye(3, dtype=jnp.float32),
                transform=sys.link.inertia.transform.replace(pos=jnp.zeros((n, 3), jnp.float32)),
            )
            link = sys.link.replace(inertia=inertia,
                                    constraint_ang_damping=jnp.full((n,), task.joint_damping, jnp.float32))
            sys = sys.replace(
                link=link,
                actuator=sys.actuator.replace(gear=jnp.asarray(task.strength, jnp.float32)),
                dof_damping=sys.dof_damping.at[3:].set(task.joint_damping),
                vel_damping=jnp.float32(task.vel_damping), ang_damping=jnp.float32(task.ang_damping),
            )
            sys = sys.tree_replace({"opt.timestep": task.dt / task.substeps})
            super().__init__(sys=sys, backend=backend, n_frames=task.substeps)
            self.name = name
            self._mass = jnp.asarray(task.masses, jnp.float32)

        def reset(self, rng: jax.Array) -> State:
            rng_q, rng_qd = jax.random.split(rng)
            noise = self.task.reset_noise
            joints = self.sys.q_size() - 3  # rootx, rootz, rooty, then the actuated joints
            q = self.sys.init_q.at[3:].add(jax.random.uniform(rng_q, (joints,), minval=-noise, maxval=noise))
            qd = jnp.zeros(self.sys.qd_size()).at[3:].set(
                jax.random.uniform(rng_qd, (joints,), minval=-noise, maxval=noise))
            pipeline_state = self.pipeline_init(q, qd)
            zero = jnp.zeros(())
            return State(pipeline_state, self._get_obs(pipeline_state), zero, zero, {}, {})

        def step(self, state: State, action: jax.Array) -> State:
            task = self.task
            before = state.pipeline_state
            after = self.pipeline_step(before, task.torque_sign * action)
            obs = self._get_obs(after)
            reward, done = task_reward(task, self._mass, before.x.pos, after.x.pos, action, self.dt)
            return state.replace(pipeline_state=after, obs=obs, reward=reward, done=done)

        @property
        def action_size(self) -> int:
            return self.sys.act_size()

        def _get_obs(self, pipeline_state) -> jax.Array:
            return task_observation(self.task, pipeline_state)

    return AuthorsLocomotion


def task_reward(task: Task, mass, pos_before, pos_after, action, dt):
    """The authors' reward and done flag of one simulator step from the bodies' positions
    (``pos``: [bodies, 3], torso first): forward velocity + healthy reward - control cost."""
    if task.forward == "com":
        com_x = lambda pos: jnp.sum(pos[:, 0] * mass) / jnp.sum(mass)  # noqa: E731
        x_velocity = (com_x(pos_after) - com_x(pos_before)) / dt
    else:
        x_velocity = (pos_after[0, 0] - pos_before[0, 0]) / dt
    reward = x_velocity + task.healthy_reward - task.ctrl_cost * jnp.sum(jnp.square(action))
    done = terminates(task, pos_after[0, 2]).astype(jnp.float32)
    return reward, done


def terminates(task: Task, torso_z):
    """The authors' termination: torso height outside ``healthy_z`` (never for HalfCheetah)."""
    if task.healthy_z is None:
        return jnp.zeros(jnp.shape(torso_z), bool)
    low, high = task.healthy_z
    return (torso_z < low) | (torso_z > high)


def task_observation(task: Task, pipeline_state) -> jax.Array:
    """[torso z, torso quaternion, joint angles, torso linear velocity, (torso angular velocity,)
    joint velocities], as the authors' ``_get_obs``."""
    x, xd = pipeline_state.x, pipeline_state.xd
    parts = [x.pos[0, 2:], x.rot[0], pipeline_state.q[3:], xd.vel[0]]
    if task.observe_angular_velocity:
        parts.append(xd.ang[0])
    parts.append(pipeline_state.qd[3:])
    return jnp.concatenate(parts)


def __getattr__(name):
    if name == "AuthorsLocomotion":
        cls = _make_class()
        globals()["AuthorsLocomotion"] = cls
        return cls
    raise AttributeError(name)
