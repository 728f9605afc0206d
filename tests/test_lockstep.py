"""safety_filter.lockstep: envs stepped together give every env exactly its own step."""

from __future__ import annotations

import numpy as np
import pytest
from pettingzoo.utils import BaseParallelWrapper

import pcc_envs
from agents.goal_seeking import GoalSeeking
from safety_filter import lockstep
from safety_filter.config import FilterConfig
from safety_filter.wrappers import SafetyFilterWrapper
from train.shaping import ProximityPenalty


def _assert_same(a, b, where="step"):
    """Exact equality of nested step values (dicts, sequences, arrays, numbers)."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for key in a:
            _assert_same(a[key], b[key], f"{where}[{key!r}]")
    elif isinstance(a, (list, tuple)) and not isinstance(a, str):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        np.testing.assert_array_equal(a, b, err_msg=where)
    else:
        assert a == b or (a != a and b != b), f"{where}: {a!r} != {b!r}"


def _filtered(model: str, n_agents: int, seed: int, coordination: str | None = None,
              wrap=None):
    env = SafetyFilterWrapper(
        pcc_envs.parallel_env(model=model, n_agents=n_agents, scenario="swap", max_steps=40),
        FilterConfig(coordination=coordination))
    env = env if wrap is None else wrap(env)
    observations, _ = env.reset(seed=seed)
    return env, observations


def _joined_sizes(monkeypatch) -> tuple[list[int], list[bool]]:
    """The number of requests of every certify_together call of the lockstep module while the
    returned switch is on."""
    sizes: list[int] = []
    recording = [False]
    original = lockstep.certify_together

    def counted(requests):
        if recording[0]:
            sizes.append(len(requests))
        return original(requests)

    monkeypatch.setattr(lockstep, "certify_together", counted)
    return sizes, recording


def _assert_steps_match(together: list, alone: list, steps: int) -> None:
    """Step the ``(env, observations)`` pairs of ``together`` with ``step_together`` and those
    of ``alone`` one by one, with the same goal-seeking actions; every step's values equal."""
    policy = GoalSeeking()
    for _ in range(steps):
        actions = [policy.act(observations, env) for env, observations in together]
        results = lockstep.step_together([env for env, _ in together], actions)
        for k, ((env, _), a, result) in enumerate(zip(alone, actions, results, strict=True)):
            _assert_same(result, env.step(a), f"env {k}")
            together[k] = (together[k][0], result[0])


@pytest.mark.parametrize(("model", "coordination"), [
    ("unicycle", "simultaneous"), ("unicycle", "sequential"), ("quadrotor", "sequential")])
def test_envs_stepped_together_match_their_own_steps(monkeypatch, model, coordination):
    n_agents, seeds, steps = 3, (0, 1, 2), 6
    together = [_filtered(model, n_agents, seed, coordination) for seed in seeds]
    alone = [_filtered(model, n_agents, seed, coordination) for seed in seeds]
    policy = GoalSeeking(keep_right=0.5)
    sizes, recording = _joined_sizes(monkeypatch)
    for _ in range(steps):
        actions = [policy.act(observations, env) for env, observations in together]
        recording[0] = True
        results = lockstep.step_together([env for env, _ in together], actions)
        recording[0] = False
        for k, ((env, _), a, result) in enumerate(zip(alone, actions, results, strict=True)):
            _assert_same(result, env.step(a), f"env {k}")
            together[k] = (together[k][0], result[0])
    # every round joins all envs' requests: all robots at once, or robot i of every env
    per_round = n_agents * len(seeds) if coordination == "simultaneous" else len(seeds)
    assert len(sizes) == steps * (1 if coordination == "simultaneous" else n_agents)
    assert set(sizes) == {per_round}


def test_an_error_of_one_env_reaches_its_own_step_only(monkeypatch):
    envs = [_filtered("unicycle", 3, seed)[0] for seed in (0, 1)]
    clean = [_filtered("unicycle", 3, seed)[0] for seed in (0, 1)]
    policy = GoalSeeking()
    actions = [policy.act(dict.fromkeys(env.agents), env) for env in envs]
    lockstep.step_together(envs, actions)  # plans to keep
    for env, a in zip(clean, actions, strict=True):
        env.step(a)
    actions = [policy.act(dict.fromkeys(env.agents), env) for env in envs]
    broken = envs[1].unwrapped
    belief = broken.belief

    def nan_belief(agent):
        good = belief(agent)
        return good._replace(cov=np.full_like(good.cov, np.nan))

    monkeypatch.setattr(broken, "belief", nan_belief)
    kept = [f._plan_states for f in envs[1].filters.values()]
    with pytest.raises(ValueError, match="cov"):
        lockstep.step_together(envs, actions)
    assert all(f._plan_states is plan for f, plan in zip(envs[1].filters.values(), kept,
                                                           strict=True))
    clean[0].step(actions[0])  # the other env took its step, as it takes it alone
    for agent in clean[0].possible_agents:
        np.testing.assert_array_equal(envs[0].unwrapped.belief(agent).mean,
                                      clean[0].unwrapped.belief(agent).mean)
        np.testing.assert_array_equal(envs[0].filters[agent]._plan_states,
                                      clean[0].filters[agent]._plan_states)
    monkeypatch.setattr(broken, "belief", belief)
    _assert_same(envs[1].step(actions[1]), clean[1].step(actions[1]), "the retry")


def test_an_interrupt_leaves_every_filter_as_it_was(monkeypatch):
    envs = [_filtered("unicycle", 3, seed) for seed in (0, 1)]
    clean = _filtered("unicycle", 3, 0)[0]
    policy = GoalSeeking()
    actions = [policy.act(observations, env) for env, observations in envs]
    lockstep.step_together([env for env, _ in envs], actions)  # a plan to keep
    clean.step(actions[0])
    kept = [f._plan_states for env, _ in envs for f in env.filters.values()]

    def interrupted(requests):
        raise KeyboardInterrupt

    monkeypatch.setattr(lockstep, "certify_together", interrupted)
    with pytest.raises(KeyboardInterrupt):
        lockstep.step_together([env for env, _ in envs], actions)
    assert all(f._plan_states is plan for f, plan in zip(
        (f for env, _ in envs for f in env.filters.values()), kept, strict=True))
    monkeypatch.undo()
    _assert_same(lockstep.step_together([envs[0][0]], [actions[0]])[0], clean.step(actions[0]))


class _Tagged(BaseParallelWrapper):
    """A user's wrapper that overrides ``step`` (so it steps on its own)."""

    def step(self, actions):
        observations, rewards, terminations, truncations, infos = self.env.step(actions)
        for info in infos.values():
            info["tagged"] = True
        return observations, rewards, terminations, truncations, infos


@pytest.mark.parametrize("wrap", [
    lambda env: ProximityPenalty(env, 0.1, 0.3),
    lambda env: ProximityPenalty(_Tagged(env), 0.1, 0.3),
], ids=["lockstep-stack", "user-wrapper-inside"])
def test_stacks_of_wrappers_step_together_as_they_step_alone(wrap):
    _assert_steps_match([_filtered("unicycle", 3, seed, wrap=wrap) for seed in (0, 1)],
                        [_filtered("unicycle", 3, seed, wrap=wrap) for seed in (0, 1)], 3)


def test_step_together_refuses_an_env_twice_and_mismatched_actions():
    env, observations = _filtered("unicycle", 2, 0)
    actions = GoalSeeking().act(observations, env)
    with pytest.raises(ValueError, match="once"):
        lockstep.step_together([env, env], [actions, actions])
    with pytest.raises(ValueError, match="actions"):
        lockstep.step_together([env], [actions, actions])


def _record_fields(record) -> dict:
    """An EpisodeRecord's fields without its wall-clock figures (its history's arrays too)."""
    import dataclasses

    fields = {f.name: getattr(record, f.name) for f in dataclasses.fields(record)
              if not f.name.endswith("_ms") and not f.name.endswith("_time_s")}
    fields["history"] = dataclasses.asdict(fields["history"])
    return fields


@pytest.mark.parametrize(("policy", "coordination"), [
    ("goal_seeking", None), ("mpc_only", None), ("mpc_only", "sequential")])
def test_episodes_run_together_give_the_records_of_their_own_runs(policy, coordination):
    # the filtered envs step together; MPC-only policies plan together (MPCOnly.act_together)
    from agents.episode import EpisodeJob, run_episode, run_episodes_together
    from agents.run import RunSpec

    spec = RunSpec(n_agents=3, scenario="random", policy=policy,
                   filter=FilterConfig(coordination=coordination),
                   env_options={"max_steps": 200}, risk_samples=100)
    seeds = [4, 5, 6]
    together = run_episodes_together([EpisodeJob(spec, seed) for seed in seeds])
    alone = [run_episode(spec, seed) for seed in seeds]
    assert len({record.steps for record in alone}) > 1  # episodes of different lengths
    for a, b in zip(together, alone, strict=True):
        _assert_same(_record_fields(a), _record_fields(b), f"seed {b.seed}")
    total = sum(r.cpu_time_s for r in together)
    assert total > 0 and all(r.cpu_time_s > 0 for r in together)  # shares of the whole run


def test_envs_of_different_models_and_sizes_step_together_as_alone():
    # one round holds a unicycle env (simultaneous) and a quadrotor env (sequential) of other
    # sizes: certify_together groups their robots by model and shape
    def make():
        return [_filtered("unicycle", 3, 0), _filtered("quadrotor", 2, 1),
                _filtered("unicycle", 2, 2)]

    _assert_steps_match(make(), make(), 4)


def test_episodes_together_take_given_envs_and_policies_and_check_them():
    from agents.episode import EpisodeJob, run_episode, run_episodes_together
    from agents.goal_seeking import GoalSeeking
    from agents.run import RunSpec

    spec = RunSpec(n_agents=3, env_options={"max_steps": 30})
    envs = [spec.make_env(), spec.make_env()]
    jobs = [EpisodeJob(None, 3), EpisodeJob(None, 4)]
    together = run_episodes_together(jobs, envs=envs, policies=[GoalSeeking(), GoalSeeking()])
    assert all(env.possible_agents for env in envs)  # given envs are not closed
    for record, seed in zip(together, (3, 4), strict=True):
        alone = run_episode(None, seed, env=spec.make_env(), policy=GoalSeeking())
        _assert_same(_record_fields(record), _record_fields(alone), f"seed {seed}")
    with pytest.raises(ValueError, match="2 jobs but 1 envs"):
        run_episodes_together(jobs, envs=envs[:1], policies=[GoalSeeking(), GoalSeeking()])
    with pytest.raises(ValueError, match="envs must be distinct"):
        run_episodes_together(jobs, envs=[envs[0], envs[0]],
                              policies=[GoalSeeking(), GoalSeeking()])
    with pytest.raises(ValueError, match="without a spec needs given envs and policies"):
        run_episodes_together(jobs, envs=envs)
