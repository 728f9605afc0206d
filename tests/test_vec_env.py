"""The SB3 VecEnv adapter over a ParallelEnv: slots, padding, truncation, seeding, workers."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from gymnasium import spaces
from pettingzoo import ParallelEnv
from stable_baselines3.common.vec_env import DummyVecEnv

from train.masked_ppo import MaskedPPO, MaskedRolloutBuffer
from train.vec_env import ParallelVecEnv


class LineEnv(ParallelEnv):
    """Agents on a line walking to 0: terminate within 0.5 of it, truncate at ``max_steps``.

    Observation ``(position, step)``, action a step in ``[-1, 1]``, reward ``-|position|``.
    Seeded starts in ``[-3, 3]``; ``reset()`` without a seed continues the RNG.
    """

    metadata = {"name": "line_v0"}

    def __init__(self, n_agents: int = 3, max_steps: int = 8) -> None:
        self.possible_agents = [f"robot_{i}" for i in range(n_agents)]
        self.agents: list[str] = []
        self.max_steps = max_steps
        self.render_mode = None
        self.resets = 0
        self._rng = np.random.default_rng()
        self._obs_space = spaces.Box(-10.0, 10.0, (2,), np.float32)
        self._act_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Box:
        return self._act_space

    def reset(self, seed=None, options=None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.resets += 1
        self.agents = list(self.possible_agents)
        self._t = 0
        self._pos = dict(zip(self.agents, self._rng.uniform(-3, 3, len(self.agents)), strict=True))
        return {a: self._obs(a) for a in self.agents}, {a: {} for a in self.agents}

    def step(self, actions):
        self._t += 1
        for agent, action in actions.items():
            self._pos[agent] += float(np.clip(action[0], -1, 1))
        done = {a: abs(self._pos[a]) < 0.5 for a in actions}
        truncated = {a: self._t >= self.max_steps and not done[a] for a in actions}
        obs = {a: self._obs(a) for a in actions}
        rewards = {a: -abs(self._pos[a]) for a in actions}
        infos = {a: {"goal_reached": done[a]} for a in actions}
        self.agents = [a for a in self.agents if not (done[a] or truncated[a])]
        return obs, rewards, done, truncated, infos

    def scale(self, factor: float) -> float:
        return factor * len(self.agents)

    def torch_threads(self) -> int:
        import torch

        return torch.get_num_threads()

    def _obs(self, agent: str) -> np.ndarray:
        return np.array([self._pos[agent], self._t], dtype=np.float32)


def make_vec(n_copies: int = 2, subprocess: bool = False, **kwargs) -> ParallelVecEnv:
    return ParallelVecEnv([functools.partial(LineEnv, **kwargs)] * n_copies,
                          subprocess=subprocess, success_key="goal_reached")


def rollout(venv: ParallelVecEnv, seed: int, n_steps: int, policy=None) -> list[tuple]:
    """``(obs, rewards, dones)`` of ``n_steps`` steps from ``seed`` with a fixed policy."""
    venv.seed(seed)
    obs = venv.reset()
    policy = policy or (lambda o: -0.6 * np.sign(o[:, :1]))
    trace = [(obs, None, None)]
    for _ in range(n_steps):
        obs, rewards, dones, _ = venv.step(policy(obs))
        trace.append((obs, rewards, dones))
    return trace


def assert_same_trace(a: list[tuple], b: list[tuple]) -> None:
    for step_a, step_b in zip(a, b, strict=True):
        for x, y in zip(step_a, step_b, strict=True):
            np.testing.assert_array_equal(x, y)


def test_slots_follow_possible_agents_of_each_copy():
    venv = make_vec(n_copies=2, n_agents=3)
    assert venv.num_envs == 6 and venv.n_agents == 3
    assert venv.observation_space.shape == (2,) and venv.action_space.shape == (1,)
    assert venv.reset().shape == (6, 2)
    obs, _, _, infos = venv.step(np.zeros((6, 1)))
    assert [info["goal_reached"] is not None for info in infos] == [True] * 6
    assert venv.env_steps == 2 and venv.agent_steps == 6


def test_same_seed_same_rollouts_and_other_seed_differs():
    a = rollout(make_vec(), seed=7, n_steps=30)
    b = rollout(make_vec(), seed=7, n_steps=30)
    assert_same_trace(a, b)
    c = rollout(make_vec(), seed=8, n_steps=30)
    assert not np.array_equal(a[0][0], c[0][0])


def test_seed_gives_each_copy_the_seed_of_its_first_slot():
    venv = make_vec(n_copies=2, n_agents=3)
    venv.seed(10)
    obs = venv.reset()
    for k, seed in enumerate((10, 13)):
        single = LineEnv(n_agents=3)
        expected, _ = single.reset(seed=seed)
        np.testing.assert_array_equal(obs[3 * k:3 * k + 3], np.stack(list(expected.values())))


def test_truncation_sets_timelimit_flag_and_terminal_observation():
    venv = make_vec(n_copies=1, n_agents=2, max_steps=4)
    venv.seed(0)
    venv.reset()
    for _ in range(3):
        _, _, dones, _ = venv.step(np.zeros((2, 1)))
        assert not dones.any()
    obs, _, dones, infos = venv.step(np.zeros((2, 1)))
    assert dones.all()
    for info in infos:
        assert info["TimeLimit.truncated"] is True
        assert info["terminal_observation"][1] == 4  # the last step, not the reset observation
        assert info["episode"]["l"] == 4
        assert info["is_success"] is False
    assert (obs[:, 1] == 0).all()  # auto-reset observations


def test_termination_is_not_truncation_and_dead_slots_are_padded():
    venv = make_vec(n_copies=1, n_agents=2, max_steps=50)
    venv.seed(0)
    venv.reset()
    venv.unwrapped._copies[0].slots.env._pos.update(robot_0=1.0, robot_1=-3.0)
    # robot_0 reaches 0 in one step; robot_1 needs three steps of +1
    obs, rewards, dones, infos = venv.step(np.array([[-1.0], [1.0]]))
    assert dones.tolist() == [True, False]
    assert infos[0]["TimeLimit.truncated"] is False and infos[0]["is_success"] is True
    assert infos[0]["terminal_observation"][0] == pytest.approx(0.0)
    np.testing.assert_array_equal(obs[0], 0.0)
    obs, rewards, dones, infos = venv.step(np.array([[5.0], [1.0]]))
    assert venv.acting_mask.tolist() == [False, True]
    assert infos[0] == {"padded": True} and rewards[0] == 0 and not dones[0]
    _, _, dones, infos = venv.step(np.array([[5.0], [1.0]]))  # robot_1 arrives: copy resets
    assert dones.tolist() == [True, True]
    assert infos[0]["padded"] and "terminal_observation" not in infos[0]
    assert infos[1]["episode"]["l"] == 3
    assert venv.acting_mask.tolist() == [False, True]
    venv.step(np.zeros((2, 1)))
    assert venv.acting_mask.tolist() == [True, True]


def test_subprocess_workers_match_in_process_and_forward_errors():
    local = rollout(make_vec(), seed=3, n_steps=12)
    workers = make_vec(subprocess=True)
    try:
        assert_same_trace(local, rollout(workers, seed=3, n_steps=12))
        assert workers.get_attr("max_steps") == [8] * 6
        with pytest.raises(AttributeError):
            workers.get_attr("no_such_attribute")
    finally:
        workers.close()


def test_attribute_access_maps_slots_to_copies_once_each():
    venv = make_vec(n_copies=2, n_agents=3)
    venv.reset()
    assert venv.get_attr("resets") == [1] * 6
    venv.set_attr("max_steps", 5, indices=[3, 4])
    assert venv.get_attr("max_steps") == [8, 8, 8, 5, 5, 5]
    assert venv.env_method("scale", 2.0, indices=[0, 1]) == [6.0, 6.0]
    assert venv.env_is_wrapped(LineEnv) == [True] * 6
    assert venv.env_is_wrapped(DummyVecEnv) == [False] * 6


def test_masked_ppo_trains_only_on_live_transitions():
    venv = make_vec(n_copies=2, n_agents=3)
    model = MaskedPPO("MlpPolicy", venv, n_steps=16, batch_size=8, n_epochs=1, seed=0)
    model.learn(16 * 6)
    buffer = model.rollout_buffer
    assert isinstance(buffer, MaskedRolloutBuffer)
    n_valid = int(buffer.valid.sum())
    assert 0 < n_valid < buffer.buffer_size * buffer.n_envs  # the walkers do finish early
    valid = buffer.valid.ravel()  # flattened by the training epoch like the other arrays
    np.testing.assert_array_equal(buffer.observations[~valid], 0.0)  # padding is zeros
    sampled = np.concatenate([batch.observations.numpy() for batch in buffer.get(8)])
    assert len(sampled) == n_valid
    assert np.all(np.any(sampled != 0, axis=1))


def test_same_seed_same_ppo_training():
    def train(seed: int) -> np.ndarray:
        model = MaskedPPO("MlpPolicy", make_vec(), n_steps=16, batch_size=16, n_epochs=2,
                          seed=seed)
        model.learn(16 * 6 * 2)
        return np.concatenate([p.detach().numpy().ravel() for p in model.policy.parameters()])

    np.testing.assert_array_equal(train(0), train(0))
    assert not np.array_equal(train(0), train(1))


def _buffers_after(venv: ParallelVecEnv, seed: int, rollouts: int = 2) -> tuple[dict, np.ndarray]:
    """The last rollout buffer's arrays and the final parameters of a seeded MaskedPPO run."""
    model = MaskedPPO("MlpPolicy", venv, n_steps=12, batch_size=12, n_epochs=1, seed=seed,
                      device="cpu", policy_kwargs={"net_arch": [8]})
    try:
        model.learn(rollouts * 12 * venv.num_envs)
    finally:
        venv.close()
    buffer = model.rollout_buffer
    n_envs = buffer.n_envs
    arrays = {name: np.array(getattr(buffer, name)).reshape(n_envs, buffer.buffer_size, -1)
              for name in ("observations", "actions", "rewards", "episode_starts", "values",
                           "log_probs", "advantages", "returns", "valid")}
    return arrays, np.concatenate([p.detach().numpy().ravel() for p in model.policy.parameters()])


def test_ppo_rollouts_equal_in_process_and_in_worker_processes():
    # each copy samples its actions from its own stream where it lives (train.copy_rollout):
    # worker processes give the in-process run's buffers and parameters bit for bit
    local, local_params = _buffers_after(make_vec(n_copies=2), seed=3)
    remote, remote_params = _buffers_after(make_vec(n_copies=2, subprocess=True), seed=3)
    for name in local:
        np.testing.assert_array_equal(local[name], remote[name], err_msg=name)
    np.testing.assert_array_equal(local_params, remote_params)
    assert 0 < local["valid"].mean() < 1  # padding happened and was masked


def test_worker_processes_run_torch_on_one_thread():
    # their forward passes are tiny; one worker per copy on all cores would oversubscribe them
    venv = make_vec(n_copies=2, subprocess=True)
    try:
        assert venv.env_method("torch_threads") == [1] * venv.num_envs
    finally:
        venv.close()


def test_a_copys_first_rollout_does_not_depend_on_the_other_copies():
    # copy 1 of a 2-copy VecEnv seeded 5 starts from seed 5 + n_agents, for its episodes and
    # its sampling stream, so its slots of the first rollout are those of a 1-copy VecEnv
    # seeded 8 holding the same policy parameters
    n_agents = 3
    model = MaskedPPO("MlpPolicy", make_vec(n_copies=2, n_agents=n_agents), n_steps=12,
                      batch_size=12, n_epochs=1, seed=5, device="cpu",
                      policy_kwargs={"net_arch": [8]})
    alone = MaskedPPO("MlpPolicy", make_vec(n_copies=1, n_agents=n_agents), n_steps=12,
                      batch_size=12, n_epochs=1, seed=5 + n_agents, device="cpu",
                      policy_kwargs={"net_arch": [8]})
    alone.policy.load_state_dict(model.policy.state_dict())
    buffers = []
    for ppo in (model, alone):
        ppo._setup_learn(12 * ppo.env.num_envs, callback=None)
        ppo.collect_rollouts(ppo.env, ppo._init_callback(None), ppo.rollout_buffer, 12)
        buffers.append(ppo.rollout_buffer)
    both, single = buffers
    for name in ("observations", "actions", "rewards", "episode_starts", "values", "log_probs",
                 "valid"):
        np.testing.assert_array_equal(getattr(both, name)[:, n_agents:],
                                      getattr(single, name), err_msg=name)
    assert not np.array_equal(both.actions[:, :n_agents], both.actions[:, n_agents:])


def test_a_stopping_callback_stops_the_copy_rollout_at_its_step():
    from stable_baselines3.common.callbacks import BaseCallback

    class StopAt(BaseCallback):
        def _on_step(self) -> bool:
            return self.n_calls < 5

    venv = make_vec(n_copies=2)
    model = MaskedPPO("MlpPolicy", venv, n_steps=12, batch_size=12, n_epochs=1, seed=0,
                      device="cpu")
    model.learn(10 * 12 * venv.num_envs, callback=StopAt())
    assert model.num_timesteps == 5 * venv.num_envs  # SB3 counts the step it stopped at
    assert venv.env_steps == 12 * 2  # the copies ran their whole rollout


def test_a_slots_host_steps_its_copies_in_lockstep_as_they_step_alone():
    from train.agent_slots import AgentSlots, SlotsHost

    host = SlotsHost()
    for k in range(2):
        host.add(k, functools.partial(LineEnv, n_agents=2), None)
    alone = [AgentSlots(LineEnv(n_agents=2)) for _ in range(2)]
    for k, slots in enumerate(alone):
        host.call(k, "reset", k, {})
        slots.reset(k, {})
    actions = [np.full((2, 1), 0.5), np.full((2, 1), -0.5)]
    for together, slots, a in zip(host.call(None, "steps", [0, 1], actions), alone, actions,
                                  strict=True):
        own = slots.step(a)
        for i in (0, 1, 2, 4):  # observations, rewards, dones, acted
            np.testing.assert_array_equal(together[i], own[i])
        assert [info.keys() for info in together[3]] == [info.keys() for info in own[3]]
    with pytest.raises(ValueError, match="host method"):
        host.call(None, "close")
