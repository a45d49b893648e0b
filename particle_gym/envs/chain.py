"""Single Gymnasium environments: each is a view of a batch of one (``envs/batch.py``)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from particle_gym.envs.batch import (
    RENDER_MODES,
    BounceBatch,
    ChainBatch,
    InvalidArgumentError,
    ReachBatch,
)


def check_render_mode(render_mode):
    if render_mode is not None and render_mode not in RENDER_MODES:
        raise InvalidArgumentError(
            f"render_mode must be None or one of {list(RENDER_MODES)}, got {render_mode!r}")
    return render_mode


def first(info: dict) -> dict:
    """The single-env view of a batch info dict: element 0 of every array."""
    return {key: value[0] for key, value in info.items()}


class ChainEnv(gym.Env):
    """Shared machinery of the chain envs; see :class:`ChainReachEnv` for the documentation."""

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 20}
    batch_class: type[ChainBatch] = ChainBatch

    def __init__(self, render_mode: str | None = None, **kwargs):
        params = self.batch_class.params_class.from_kwargs(**kwargs)
        self.render_mode = check_render_mode(render_mode)
        self.batch = self.batch_class(1, params)
        self.action_space = self.batch.single_action_space
        self.observation_space = self.batch.single_observation_space
        self.metadata = {**self.metadata, "render_fps": 1.0 / params.ctrl_dt}
        self._renderer = None

    @property
    def params(self):
        return self.batch.params

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self.batch._check_options(options)  # before reseeding: a refused reset changes nothing
        super().reset(seed=seed)
        self.batch.reset_env(0, self.np_random, options)
        if self.render_mode == "human":
            self.render()
        return self.batch.observe()[0], first(self.batch.reset_info())

    def step(self, action):
        obs, reward, terminated, info = self.batch.step_single(action)
        if self.render_mode == "human":
            self.render()
        return obs, reward, terminated, False, info

    def get_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of (x, v), each (n_particles, dim) float64, m and m/s."""
        return self.batch.get_state(0)

    def set_state(self, x, v) -> None:
        """Set positions x (m) and velocities v (m/s), each (n_particles, dim); validated."""
        self.batch.set_state(0, x, v)

    def render(self):
        if self.render_mode is None:
            gym.logger.warn(
                "render() was called without a render_mode; pass render_mode='rgb_array' or "
                "'human' to gym.make")
            return None
        if self._renderer is None:
            from particle_gym.envs.rendering import ChainRenderer

            self._renderer = ChainRenderer(self.batch, self.render_mode, self.metadata["render_fps"])
        return self._renderer.render(0)

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class ChainReachEnv(ChainEnv):
    """
    ## Description

    A chain of ``n_particles`` point masses joined by damped springs between neighbours lies in
    a box under gravity (along -y) and viscous drag, and bounces off the box's walls with
    restitution. The agent pushes the actuated particles (all of them, or only the head,
    particle 0) with bounded forces; the goal is to bring the chain's **last particle** (the tail)
    within ``success_radius`` of a target drawn at reset inside the box.

    Physics: Witkin's particle-system model (``particle_gym.physics``): each ``step`` holds the
    control forces constant and advances ``ctrl_dt`` seconds in ``substeps`` substeps of the
    chosen ``integrator``, with point-plane collisions (``V' = V_T - k_r V_N`` plus a penetration
    fix) after every substep. The box spans ``[-w/2, w/2]`` on x, ``[0, h]`` on y (the floor is
    y = 0) and ``[-D/2, D/2]`` on z when ``dim=3``, with ``box_size = (w, h[, D])``.

    ## Action Space

    ``Box(-1, 1, (n_actuated * dim,), float32)``, with n_actuated = ``n_particles`` for
    ``actuated="all"`` and 1 for ``"head"``. Entry ``i * dim + k`` is the force on actuated
    particle i along axis k in units of ``max_force``: the force is ``max_force * action`` N, so
    a zero action applies no force. Actions outside [-1, 1] are clipped; a non-finite action or one
    of the wrong shape raises ``ValueError``.

    ## Observation Space

    ``Box(low, high, (2 n d + 2 d,), float64)``; n = ``n_particles``, d = ``dim``. The bounds are
    finite and hold: positions lie in the box (collisions put them back), speeds stay below the
    divergence speed limit ``env.unwrapped.batch.speed_limit`` (m/s; a faster state is never
    returned, see Episode End).

    | index                    | observation                                  | unit |
    |--------------------------|----------------------------------------------|------|
    | 0 .. n d - 1             | particle positions x, particle-major         | m    |
    | n d .. 2 n d - 1         | particle velocities v, particle-major        | m/s  |
    | 2 n d .. 2 n d + d - 1   | target position                              | m    |
    | 2 n d + d .. 2 n d + 2d-1| target - tail position                       | m    |

    ## Rewards

    ``reward = reward_distance + reward_ctrl`` with
    ``reward_distance = -|x_tail - target|`` (m) and
    ``reward_ctrl = -ctrl_cost_weight * sum(action**2)`` (action after clipping).
    ``info`` holds ``distance``, ``is_success`` (distance < ``success_radius``),
    ``reward_distance``, ``reward_ctrl``, and, for every chain env, ``energy`` (J: kinetic +
    gravitational + spring), ``n_contacts`` (wall impacts during the step) and ``diverged``.

    ## Starting State

    The chain lies straight along x, centred on x = 0, at height 0.1 m, and every position and
    velocity coordinate gets uniform noise in ``[-reset_noise_scale, reset_noise_scale]`` (m,
    m/s); positions are clipped into the box. The target is uniform in the box shrunk by 10 % of
    its size on each side, or ``reset(options={"target": ...})`` sets it.

    ## Episode End

    Terminated when the tail is within ``success_radius`` of the target (success), or when the
    numerics diverge: a non-finite state or a particle speed beyond a bound derived from the
    forces (10 times the speed a particle gains crossing the box diagonal under gravity,
    ``max_force`` and a spring stretched across the box). A diverged step returns the state
    before the step (finite), ``info["diverged"] = True`` and ``terminated = True``.
    Truncated after 200 steps (the registered ``max_episode_steps``; 10 s with the default
    ``ctrl_dt``).

    ## Arguments

    ``gym.make("particle_gym/ChainReach-v0", **kwargs)``; an unknown or out-of-range argument
    raises ``ValueError`` naming it.

    | Parameter         | Type        | Default      | Unit   | Description                                          |
    |-------------------|-------------|--------------|--------|------------------------------------------------------|
    | n_particles       | int         | 4            | -      | particles in the chain, 2 to 1000                    |
    | dim               | int         | 2            | -      | spatial dimension, 2 or 3                            |
    | particle_mass     | float       | 0.1          | kg     | mass of each particle                                |
    | spring_stiffness  | float       | 100.0        | N/m    | stiffness k_s of each neighbour spring               |
    | spring_damping    | float       | 0.5          | N s/m  | damping k_d of each spring                           |
    | rest_length       | float       | 0.2          | m      | rest length of each spring                           |
    | gravity           | float       | 9.81         | m/s^2  | gravitational acceleration along -y, >= 0            |
    | drag              | float       | 0.05         | N s/m  | viscous drag coefficient k_drag, f = -k_drag v       |
    | restitution       | float       | 0.8          | -      | coefficient of restitution k_r of the walls, [0, 1]  |
    | box_size          | float/tuple | 2.0          | m      | box extent per axis (w, h) or (w, h, D); a float: a square/cube |
    | ctrl_dt           | float       | 0.05         | s      | simulated time per step (action)                     |
    | substeps          | int or str  | 3            | -      | integrator substeps per step, or "auto"              |
    | integrator        | str         | "rk4"        | -      | "euler", "semi_implicit_euler", "midpoint", "rk4", "verlet", "implicit_euler" |
    | max_force         | float       | 1.5          | N      | force on an actuated particle at action 1            |
    | actuated          | str         | "all"        | -      | "all" particles, or "head" (particle 0 only)         |
    | reset_noise_scale | float       | 0.05         | m, m/s | half-width of the uniform reset noise                |
    | parallel          | bool or str | "auto"       | -      | threads over a vector env's batch: "auto", True, False |
    | success_radius    | float       | 0.1          | m      | tail-to-target distance counted as success           |
    | ctrl_cost_weight  | float       | 0.05         | -      | weight of the control cost                           |
    | render_mode       | str or None | None         | -      | None, "rgb_array" or "human"                         |

    The defaults: a 0.6 m chain of four 0.1 kg particles, all actuated with up to 1.5 N (1.5 times a
    particle's 0.98 N weight: the agent can lift the chain, but a random policy does not reach the
    target by chance), in a 2 m x 2 m box. The springs' fastest mode has
    omega <= sqrt(4 k_s/m) = 63 rad/s, so RK4 at h = ctrl_dt/substeps = 0.0167 s runs at
    h omega = 1.05, inside its 2.83 stability limit; the work-precision report
    (``docs/accuracy.md``) picks rk4 x 3 as the cheapest setting with a position error below 1e-3 m
    after 1 s of free motion. ``substeps="auto"`` takes the fewest substeps that keep the
    integrator stable on the scene (a Gershgorin bound on the spring graph's stiffest frequency and
    damping; ``particle_gym.physics.substeps``); the value in use is ``env.unwrapped.batch.substeps``
    and ``info["substeps"]`` at reset.

    ``parallel`` matters for ``gym.make_vec``: ``"auto"`` steps a batch of at least 64 envs in two
    or more blocks (65 envs and up; 64 for implicit_euler, one env per block) with numba's
    threads; ``False`` keeps it on one thread, the better choice on a machine whose cores are busy
    with other work (a 2-thread step waits for the slower thread; ``docs/benchmarks.md``,
    section 2). Results are the same either way.

    ## Version History

    * v0: initial release.
    """

    batch_class = ReachBatch


class ChainBounceEnv(ChainEnv):
    """
    ## Description

    The chain of :class:`ChainReachEnv` (same physics, same box), but the control forces are too
    weak to lift it: by default ``max_force`` = 0.5 N on each 0.1 kg particle, half its weight.
    The chain starts falling from ``start_height``; the goal is to **pump its bounces off the
    floor** until its centre of mass reaches ``target_height``. Height can only be gained by
    bouncing: pushing along the velocity adds energy in every flight, the floor's restitution
    returns a fraction ``k_r^2`` of the impact energy, and with ``restitution = 0`` the task is
    impossible. The walls are what the task is about.

    ## Action Space

    As :class:`ChainReachEnv`: ``Box(-1, 1, (n_actuated * dim,), float32)``, force
    ``max_force * action`` N on each actuated particle; clipped to [-1, 1]; non-finite or
    wrong-shaped actions raise ``ValueError``.

    ## Observation Space

    ``Box(low, high, (2 n d + 3,), float64)``, finite bounds as in :class:`ChainReachEnv`:

    | index            | observation                              | unit |
    |------------------|------------------------------------------|------|
    | 0 .. n d - 1     | particle positions x, particle-major     | m    |
    | n d .. 2 n d - 1 | particle velocities v, particle-major    | m/s  |
    | 2 n d            | height of the centre of mass             | m    |
    | 2 n d + 1        | vertical velocity of the centre of mass  | m/s  |
    | 2 n d + 2        | target_height                            | m    |

    ## Rewards

    ``reward = reward_height + reward_ctrl`` with
    ``reward_height = min(apex, box_size[1]) / target_height``, where
    ``apex = y_com + max(v_com_y, 0)^2 / (2 gravity)`` is the height the centre of mass would reach
    in free flight (its mechanical energy, in metres), and
    ``reward_ctrl = -ctrl_cost_weight * sum(action**2)``. ``info`` holds ``height``,
    ``apex_height``, ``is_success`` (the centre of mass has reached ``target_height`` at least once
    this episode), ``reward_height``, ``reward_ctrl``, ``energy``, ``n_contacts``, ``diverged``.

    ## Starting State

    The straight chain at height ``start_height`` with uniform position and velocity noise of
    half-width ``reset_noise_scale`` (m, m/s).

    ## Episode End

    Terminated only on divergence (as in :class:`ChainReachEnv`); success does not end the
    episode, the agent is rewarded for keeping the bounces high. Truncated after 200 steps.

    ## Arguments

    ``gym.make("particle_gym/ChainBounce-v0", **kwargs)``. The chain arguments of
    :class:`ChainReachEnv` apply (without ``success_radius``), with these defaults changed or
    added:

    | Parameter         | Type        | Default      | Unit   | Description                                          |
    |-------------------|-------------|--------------|--------|------------------------------------------------------|
    | n_particles       | int         | 4            | -      | particles in the chain, 2 to 1000                    |
    | dim               | int         | 2            | -      | spatial dimension, 2 or 3                            |
    | particle_mass     | float       | 0.1          | kg     | mass of each particle                                |
    | spring_stiffness  | float       | 100.0        | N/m    | stiffness k_s of each neighbour spring               |
    | spring_damping    | float       | 0.5          | N s/m  | damping k_d of each spring                           |
    | rest_length       | float       | 0.2          | m      | rest length of each spring                           |
    | gravity           | float       | 9.81         | m/s^2  | gravitational acceleration along -y, >= 0            |
    | drag              | float       | 0.05         | N s/m  | viscous drag coefficient k_drag                      |
    | restitution       | float       | 0.85         | -      | coefficient of restitution k_r of the walls, [0, 1]  |
    | box_size          | float/tuple | 2.0          | m      | box extent per axis, or one float for all axes       |
    | ctrl_dt           | float       | 0.05         | s      | simulated time per step                              |
    | substeps          | int or str  | 3            | -      | integrator substeps per step, or "auto"              |
    | integrator        | str         | "rk4"        | -      | as for ChainReach                                    |
    | max_force         | float       | 0.5          | N      | force on an actuated particle at action 1            |
    | actuated          | str         | "all"        | -      | "all" or "head"                                      |
    | reset_noise_scale | float       | 0.05         | m, m/s | half-width of the uniform reset noise                |
    | parallel          | bool or str | "auto"       | -      | threads over a vector env's batch: "auto", True, False |
    | target_height     | float       | 1.5          | m      | centre-of-mass height counted as success, (0, h]     |
    | start_height      | float       | 0.5          | m      | height the chain is dropped from, [0, h]             |
    | ctrl_cost_weight  | float       | 0.01         | -      | weight of the control cost                           |
    | render_mode       | str or None | None         | -      | None, "rgb_array" or "human"                         |

    ## Version History

    * v0: initial release.
    """

    batch_class = BounceBatch
