"""dm_control suite tasks behind a minimal step/reset interface (BPref's dmc2gym, without gym)."""

import os

import numpy as np

EVAL_SEED_OFFSET = 1_000_000  # the evaluation env's seed is the run's seed + this: its own episodes, never training's
# Frames are rendered without multisampling and with a 1024-texel shadow map (walker_walk's own settings: 4
# samples, 2048). On a CPU's software renderer that halves the time of a frame, and at 320x240 the frames look the
# same (docs/outputs.md). CLEANPEBBLE_RENDER_FULL=1 keeps the task's settings. Rendering never changes a run's numbers.
FAST_RENDER = {"offsamples": 0, "shadowsize": 1024}


def suite_tasks() -> dict:
    """All dm_control suite tasks as {'domain_task': (domain, task)}."""
    from dm_control import suite

    return {f"{domain}_{task}": (domain, task) for domain, task in suite.ALL_TASKS}


class DMCEnv:
    """One dm_control task: float32 observations flattened in the task's dict order, actions in [-1, 1]
    mapped affinely onto the actuator range, no action repeat, task randomness seeded with `seed`."""

    def __init__(self, name: str, seed: int):
        from dm_control import suite

        tasks = suite_tasks()
        if name not in tasks:
            examples = ", ".join(sorted(tasks)[:6])
            raise ValueError(f"unknown env {name!r}: expected a dm_control suite task 'domain_task' ({examples}, ...)")
        domain, task = tasks[name]
        self.name = name
        self._env = suite.load(domain, task, task_kwargs={"random": seed})
        spec = self._env.action_spec()
        self._low = spec.minimum.astype(np.float64)
        self._scale = (spec.maximum.astype(np.float64) - self._low) / 2.0
        self.act_dim = int(spec.shape[0])
        self.obs_dim = sum(int(np.prod(s.shape)) for s in self._env.observation_spec().values())
        steps = self._env._step_limit  # time_limit / control_timestep, as dm_control computes it
        if not np.isfinite(steps):
            raise ValueError(f"env {name!r} has no time limit; PEBBLE needs fixed-length episodes")
        self.episode_length = int(round(steps))
        self.state_dim = int(self._env.physics.get_state().size)
        self._render_set = False
        self.previous_state = None  # MuJoCo's state (qpos, qvel, act) before the last step: what a frame of it needs

    @staticmethod
    def _flat(observation) -> np.ndarray:
        return np.concatenate([np.asarray(v, dtype=np.float32).ravel() for v in observation.values()])

    def reset(self) -> np.ndarray:
        return self._flat(self._env.reset().observation)

    def step(self, action: np.ndarray):
        """Returns (obs, true reward, done). `done` is the time limit: DMC has no other terminations here."""
        a = (np.clip(action, -1.0, 1.0).astype(np.float64) + 1.0) * self._scale + self._low
        self.previous_state = self._env.physics.get_state()
        ts = self._env.step(a.astype(np.float32))
        return self._flat(ts.observation), float(ts.reward or 0.0), ts.last()

    def _physics_to_render(self):
        """The physics, with FAST_RENDER set before its first frame makes the rendering context."""
        physics = self._env.physics
        if not self._render_set:
            self._render_set = True
            if os.environ.get("CLEANPEBBLE_RENDER_FULL", "0") != "1":
                for name, value in FAST_RENDER.items():
                    setattr(physics.model.vis.quality, name, value)
        return physics

    def render(self, height: int = 240, width: int = 320) -> np.ndarray:
        """The current frame, (height, width, 3) uint8, from the task's first camera (needs MUJOCO_GL=egl)."""
        return self._physics_to_render().render(height, width, camera_id=0)

    def render_states(self, states: np.ndarray, height: int = 240, width: int = 320) -> np.ndarray:
        """Frames (n, height, width, 3) of the physics states (n, state_dim) saved by `previous_state`. Use an env
        of its own for this: the states replace this env's."""
        physics, frames = self._physics_to_render(), []
        for state in states:
            with physics.reset_context():
                physics.set_state(state)
            frames.append(physics.render(height, width, camera_id=0))
        return np.stack(frames)

    def close(self) -> None:
        """Frees MuJoCo's rendering context (call it from the thread that rendered)."""
        self._env.physics.free()

    def state_dict(self) -> dict:
        """Everything the env's future depends on: MuJoCo's full integration state, the step counter and the
        task's random state (initial states of later episodes)."""
        import mujoco

        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        m, d = self._env.physics.model.ptr, self._env.physics.data.ptr
        physics = np.empty(mujoco.mj_stateSize(m, spec))
        mujoco.mj_getState(m, d, physics, spec)
        return dict(
            physics=physics,
            step_count=self._env._step_count,
            reset_next_step=self._env._reset_next_step,
            task_random=self._env.task.random.get_state(),
        )

    def load_state_dict(self, state: dict) -> None:
        """Restores state_dict(); the forward pass recomputes derived quantities, so stepping continues bit-exactly."""
        import mujoco

        m, d = self._env.physics.model.ptr, self._env.physics.data.ptr
        mujoco.mj_setState(m, d, state["physics"], mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(m, d)
        self._env._step_count, self._env._reset_next_step = state["step_count"], state["reset_next_step"]
        self._env.task.random.set_state(state["task_random"])


def evaluate(env: DMCEnv, agent, episodes: int, video: bool = False) -> tuple:
    """Mean and std of the true return of `episodes` episodes of an agent's deterministic policy
    (its act with deterministic=True: SAC's tanh(mu), PPO's mean); with `video` the first episode's frames
    (else None)."""
    returns, frames = [], [] if video else None
    for episode in range(episodes):
        obs, done, total = env.reset(), False, 0.0
        while not done:
            if video and episode == 0:
                frames.append(env.render())  # rendering reads the state only: the returns are the same
            obs, reward, done = env.step(agent.act(obs, deterministic=True))
            total += reward
        returns.append(total)
    return float(np.mean(returns)), float(np.std(returns)), None if frames is None else np.stack(frames)


def random_policy_returns(name: str, seeds, episodes: int) -> list:
    """True returns of uniformly random actions on the scripts' evaluation env of each seed (seed + 1,000,000):
    the floor a learning curve is read against (benchmarks/learning.py, tests/test_learning.py)."""
    returns = []
    for seed in seeds:
        env, rng = DMCEnv(name, seed + EVAL_SEED_OFFSET), np.random.default_rng(seed)
        for _ in range(episodes):
            env.reset()
            done, total = False, 0.0
            while not done:
                _, reward, done = env.step(rng.uniform(-1.0, 1.0, env.act_dim))
                total += reward
            returns.append(total)
    return returns
