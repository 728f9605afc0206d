"""``pcc bench env [--json]``: environment throughput against PettingZoo's MPE ``simple_spread``.

Agent-steps per second (number of per-agent actions consumed by ``step`` per second of time
spent inside ``step``) of the ``pcc_envs`` ParallelEnv, unicycle and quadrotor, ``random``
scenario (3 obstacles), no safety filter, and of ``mpe2``'s ``simple_spread_v4`` with
continuous actions and as many agents, all in the same process. Actions are uniform random in
each action space, drawn before timing. An episode is reset (untimed) as soon as any agent is
done, so every timed step carries all ``n`` agents, as MPE's always do. Repetitions of the
environments are interleaved so that machine load affects them alike; the figure is the median
over repetitions, and the ratio is ours over MPE's.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

from agents.run import dumps

_PEER = "mpe2 simple_spread_v4"


def register(subparsers: argparse._SubParsersAction, bench_subparsers) -> None:
    parser = bench_subparsers.add_parser(
        "env",
        help="agent-steps/s of the pcc_envs ParallelEnv vs mpe2 simple_spread (4, 16 agents)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.add_argument("--agents", type=int, nargs="+", default=[4, 16], help="agent counts")
    parser.add_argument("--steps", type=int, default=400, help="timed steps per repetition")
    parser.add_argument("--repeats", type=int, default=5, help="repetitions per environment")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    results = []
    for n in args.agents:
        factories = _factories(n)
        samples: dict[str, list[float]] = {name: [] for name in factories}
        envs = {name: make() for name, make in factories.items()}
        for env in envs.values():  # warm-up: caches, first allocations
            _agent_steps_per_second(env, min(args.steps, 50), seed=0)
        for repeat in range(args.repeats):
            for name, env in envs.items():
                samples[name].append(_agent_steps_per_second(env, args.steps, seed=1 + repeat))
        peer = float(np.median(samples[_PEER]))
        for name, values in samples.items():
            median = float(np.median(values))
            results.append(
                {
                    "n_agents": n,
                    "env": name,
                    "agent_steps_per_s": median,
                    "samples": values,
                    "ratio_vs_mpe": median / peer,
                }
            )
    report = {"steps": args.steps, "repeats": args.repeats, "peer": _PEER, "results": results}
    if args.json:
        print(dumps(report, indent=2))
    else:
        print(f"{'agents':>6}  {'environment':<32} {'agent-steps/s':>14} {'ratio vs MPE':>13}")
        for row in results:
            print(
                f"{row['n_agents']:>6}  {row['env']:<32} {row['agent_steps_per_s']:>14.0f} "
                f"{row['ratio_vs_mpe']:>13.2f}"
            )
        print(f"(medians of {args.repeats} x {args.steps} steps, uniform random actions)")
    return 0


def _factories(n: int) -> dict[str, Callable]:
    from mpe2 import simple_spread_v4

    import pcc_envs

    return {
        "pcc_envs unicycle (random)": lambda: pcc_envs.parallel_env(
            model="unicycle", n_agents=n, scenario="random", max_steps=10**9
        ),
        "pcc_envs quadrotor (random)": lambda: pcc_envs.parallel_env(
            model="quadrotor", n_agents=n, scenario="random", max_steps=10**9
        ),
        _PEER: lambda: simple_spread_v4.parallel_env(
            N=n, max_cycles=10**9, continuous_actions=True
        ),
    }


def _agent_steps_per_second(env, steps: int, seed: int) -> float:
    """Per-agent actions consumed per second spent in ``env.step`` over ``steps`` steps."""
    import numpy as np

    env.reset(seed=seed)
    space = env.action_space(env.possible_agents[0])
    rng = np.random.default_rng(seed)
    n = len(env.possible_agents)
    actions = rng.uniform(space.low, space.high, (steps, n, *space.shape)).astype(space.dtype)
    agent_steps, elapsed = 0, 0.0
    for k in range(steps):
        if len(env.agents) < n:
            env.reset()
        step_actions = {agent: actions[k, i] for i, agent in enumerate(env.agents)}
        start = time.perf_counter()
        env.step(step_actions)
        elapsed += time.perf_counter() - start
        agent_steps += len(step_actions)
    return agent_steps / elapsed
