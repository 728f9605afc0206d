"""The filter decides what it decided at commit 36c0bda on seeded closed-loop episodes.

The test replays them and compares with the stored numbers, so that a change meant
to make the filter faster cannot change what it decides. The stored file was written by
``python tests/test_filter_reference.py`` at commit 36c0bda (before the performance
work of issue 14); rerun it only for a change that is *meant* to change decisions. The
quadrotor episode was re-recorded when the filter's plan after its first input became the
model's continuation (``Kinematics.filter_continuation``: a quadrotor plan comes to rest).
All four were re-recorded when the covariance recursion became one CasADi function
(:func:`pcc_envs.ekf.propagate_covariance`): its rounding differs from numpy's, the closed
loop amplifies that beyond the tolerance, and every discrete decision of the old recording
(active rows, fallbacks and their actions, the flags) was unchanged. The quadrotor episode
was re-recorded again when the initial mean error came from per-robot covariances
(``EnvConfig.initial_measurements``; the recordings keep the one-measurement start belief):
the same draw, rounded differently, and every decision unchanged. All four were re-recorded
when the optimal half-space's candidates became one CasADi function
(:mod:`safety_filter.halfspace`): on recorded filter pairs its directions and bounds match
numpy's to rounding; in the closed loop one report counted one more active row (a row well
inside its boundary whose HPIPM multiplier, solver noise, crossed the threshold that counts a
row as active), and every other decision was unchanged.

What must match: every discrete decision exactly (active rows, fallback actions, flags), and
the numbers to :data:`TOLERANCES`. Those cover the floating-point rounding of another machine
(CPU, BLAS, numpy build), which the closed loop amplifies step by step, most in the weakly
determined inputs at the end of a quadrotor plan; the recording machine itself reproduces
the numbers far more closely. A change that alters a decision, or the filter's arithmetic
beyond rounding, moves them by more.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).parent / "data" / "filter_reference.npz"

# the filter defaults when the reference was recorded (36c0bda); "_default" below means these
RECORDED_DEFAULTS = {"epsilon": 0.1, "margin": 0.2, "risk_allocation": "step",
                     "plan_uncertainty": "open_loop", "rti_refinements": 0,
                     "coordination": "simultaneous"}
# name: (model, robots, scenario, steps, filter options, goal-seeking keep_right)
EPISODES = {
    "unicycle4_random_episode": ("unicycle", 4, "random", 40,
                                 {"epsilon": 0.05, "risk_allocation": "episode", "margin": 0.0,
                                  "plan_uncertainty": "open_loop", "rti_refinements": 0,
                     "coordination": "simultaneous"},
                                 0.8),
    "unicycle4_swap_default": ("unicycle", 4, "swap", 40, RECORDED_DEFAULTS, 0.8),
    "quadrotor3_swap_default": ("quadrotor", 3, "swap", 25, RECORDED_DEFAULTS, 0.5),
    "unicycle4_swap_horizon": ("unicycle", 4, "swap", 30,
                               {**RECORDED_DEFAULTS, "risk_allocation": "horizon"}, 0.8),
}
SEED = 3
SCALARS = ("max_slack", "applied_slack", "correction_norm", "step_risk", "step_budget",
           "episode_risk", "risk_remaining", "risk_excess")
FLAGS = ("fallback", "turned_away", "overspent")


def run(name: str) -> dict[str, np.ndarray]:
    """The filter's outputs of every agent-step of episode ``name``, stacked over steps
    (agents in the env's order): actions, plans, SolveInfo numbers and flags."""
    import pcc_envs
    from agents.goal_seeking import GoalSeeking
    from safety_filter.config import FilterConfig
    from safety_filter.wrappers import SafetyFilterWrapper

    model, robots, scenario, steps, options, keep_right = EPISODES[name]
    env = SafetyFilterWrapper(
        # the recording's start belief: one measurement (initial_measurements=1)
        pcc_envs.parallel_env(model=model, n_agents=robots, scenario=scenario, max_steps=steps,
                              initial_measurements=1),
        FilterConfig(**options),
    )
    # the nominal of the recording: straight at the (offset) goal, no route around obstacles
    policy = GoalSeeking(keep_right=keep_right, route_around_obstacles=False)
    observations, _ = env.reset(seed=SEED)
    policy.reset(SEED)
    agents = list(env.agents)
    out: dict[str, list] = {"actions": [], "plan_states": [], "plan_inputs": [], "plan_covs": [],
                            "n_active": [], "fallback_action": []}
    for key in SCALARS + FLAGS:
        out[key] = []
    while env.agents:
        actions = policy.act(observations, env)
        observations, _, _, _, infos = env.step(actions)
        live = [a for a in agents if a in infos and "filter" in infos[a]]
        if len(live) != len(agents):
            break
        filt = [infos[a]["filter"] for a in agents]
        out["actions"].append([actions[a] for a in agents])
        for key in ("plan_states", "plan_inputs"):
            out[key].append([f[key] for f in filt])
        out["plan_covs"].append([f["plan_covs"][[1, -1]] for f in filt])  # first and last step
        for key in SCALARS + FLAGS:
            out[key].append([float(f[key]) for f in filt])
        out["n_active"].append([len(f["active_constraints"]) for f in filt])
        out["fallback_action"].append([str(f["fallback_action"]) for f in filt])
    return {key: np.array(value) for key, value in out.items()}


# absolute tolerances per recorded key (module docstring); keys not listed must match exactly
TOLERANCES = {"actions": 1e-4, "plan_states": 1e-3, "plan_inputs": 1e-2, "plan_covs": 1e-5,
              **{key: 1e-4 for key in SCALARS}}
DECISIONS = ("n_active", "fallback_action", *FLAGS)


@pytest.mark.parametrize("name", list(EPISODES))
def test_filter_reproduces_the_reference_episode(name):
    reference = np.load(DATA)
    result = run(name)
    assert set(result) == set(TOLERANCES) | set(DECISIONS)
    for key, value in result.items():
        expected = reference[f"{name}/{key}"]
        assert value.shape == expected.shape, key
        if key in DECISIONS:
            np.testing.assert_array_equal(value, expected, err_msg=key)
        else:
            np.testing.assert_allclose(value, expected, rtol=0, atol=TOLERANCES[key],
                                       err_msg=key)


def main() -> int:
    arrays = {}
    for name in EPISODES:
        for key, value in run(name).items():
            arrays[f"{name}/{key}"] = value
        print(name, arrays[f"{name}/actions"].shape, file=sys.stderr)
    DATA.parent.mkdir(exist_ok=True)
    np.savez_compressed(DATA, **arrays)
    return 0


if __name__ == "__main__":
    sys.exit(main())
