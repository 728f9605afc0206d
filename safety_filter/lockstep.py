"""Step several independent envs with every robot's certification in one call.

:func:`~safety_filter.filter.certify_together` does the work outside the MPC solves for all the
robots of a call at once, and on a filter's small arrays most of that work is the per-call
overhead. The robots of one env step are one such call; the robots of *several* envs (the
copies of a vectorised training env, the episodes of an evaluation) can be one call too, as
long as each env's step waits for its certification. So a :class:`LockstepWrapper`'s ``step``
is written as a generator, :meth:`LockstepWrapper.stepping`, which yields the certification
requests of the step (:data:`~safety_filter.filter.CertifyRequest` lists) and receives their
results, possibly several times (``coordination="sequential"`` certifies robot after robot),
and returns what ``step`` returns:

* :func:`run` drives one such generator with one ``certify_together`` call per request list:
  ``LockstepWrapper.step`` is ``run(self.stepping(actions))``;
* :func:`step_together` drives the steps of several envs side by side: at every round the
  request lists of all envs still certifying are joined into one ``certify_together`` call.

``certify_together`` computes every robot's numbers as its own call would (robot by robot or
pair by pair inside the batched calls), so :func:`step_together` gives every env exactly what
its own ``step`` gives (tested, with both coordinations). If the joined call raises, every
filter in it is restored to its state before the call and each env's requests are certified
alone, so an error reaches the step it belongs to, as in its own ``step``.

A wrapper that only post-processes its inner env's step overrides ``stepping`` with ``result =
yield from stepping(self.env, actions)``; :func:`stepping` of an env that is not a
``LockstepWrapper`` (the bare env, a wrapper of the user's, a subclass that overrides
``step``) is its plain ``step``, certified inside it, so any stack of wrappers steps together
correctly, and in one call as far as its wrappers allow.
"""

from __future__ import annotations

from collections.abc import Callable, Generator, Sequence
from typing import Any

from pettingzoo.utils import BaseParallelWrapper

from safety_filter.filter import CertifyRequest, SolveInfo, certify_together

StepReturn = tuple[dict, dict, dict, dict, dict]
"""What a PettingZoo ``ParallelEnv.step`` returns: observations, rewards, terminations,
truncations, infos (each keyed by agent)."""

CertifyResult = list[tuple[Any, SolveInfo]]
"""``certify_together``'s result for one request list: ``(u_safe, report)`` per request."""

Stepping = Generator[list[CertifyRequest], CertifyResult, Any]
"""A step as a generator: yields request lists, is sent their results, returns the step's
value (a :data:`StepReturn` for a ``ParallelEnv``)."""


class LockstepWrapper(BaseParallelWrapper):
    """A PettingZoo parallel wrapper whose ``step`` is the generator :meth:`stepping` (module
    docstring), so that :func:`step_together` can certify its robots together with other
    envs'. Overriding ``step`` instead opts a subclass out (it then steps on its own)."""

    def step(self, actions: dict[str, Any]) -> StepReturn:
        return run(self.stepping(actions))

    def stepping(self, actions: dict[str, Any]) -> Stepping:
        """This wrapper's step as a generator of certification requests; by default the inner
        env's (this wrapper changes nothing)."""
        return (yield from stepping(self.env, actions))


def stepping(env: Any, actions: Any) -> Stepping:
    """``env.step(actions)`` as a generator: ``env``'s own :meth:`LockstepWrapper.stepping`
    where its ``step`` is the lockstep one, else one that yields nothing and returns
    ``env.step(actions)``."""
    if isinstance(env, LockstepWrapper) and type(env).step is LockstepWrapper.step:
        return env.stepping(actions)
    return _plain(env, actions)


def _plain(env: Any, actions: Any) -> Stepping:
    """``env.step(actions)`` as a generator that yields nothing."""
    yield from ()
    return env.step(actions)


def run(step: Stepping) -> Any:
    """Drive one step generator, each request list certified by one ``certify_together``
    call; its value. An error of a call is raised inside the generator (which restores what
    it changed and re-raises it)."""
    try:
        requests = next(step)
        while True:
            try:
                results = certify_together(requests)
            except BaseException as error:  # handed to the step, which restores and re-raises
                requests = step.throw(error)
            else:
                requests = step.send(results)
    except StopIteration as stop:
        return stop.value


def step_together(envs: Sequence[Any], actions: Sequence[Any]) -> list[Any]:
    """``[env.step(a) for env, a in zip(envs, actions)]``, the same values, with the robots of
    all envs certified together round by round (module docstring).

    Args:
        envs: distinct envs (each appears once), ``LockstepWrapper`` stacks or any env.
        actions: one ``step`` argument per env.

    Raises:
        ValueError: if an env appears twice or the lengths differ.
        Exception: the first env's error, after every other env has finished its step (as
            separate ``step`` calls of which one raises would leave the others stepped).
    """
    if len(envs) != len(actions):
        raise ValueError(f"step_together: {len(envs)} envs but {len(actions)} actions")
    if len({id(env) for env in envs}) != len(envs):
        raise ValueError("step_together: every env must appear once")
    return drive_together([stepping(env, a) for env, a in zip(envs, actions, strict=True)])


def drive_together(steps: Sequence[Stepping]) -> list[Any]:
    """The values of several step generators, driven side by side (:func:`step_together`;
    the generators must not share a filter). On an interrupt (``KeyboardInterrupt``) every
    unfinished generator is closed, so each restores what it changed, and the interrupt
    propagates."""
    values: list[Any] = [None] * len(steps)
    errors: list[BaseException | None] = [None] * len(steps)
    pending: dict[int, list[CertifyRequest]] = {}

    def advance(k: int, send: CertifyResult | None = None,
                error: BaseException | None = None) -> None:
        step = steps[k]
        try:
            if error is not None:
                requests = step.throw(error)
            elif send is not None:
                requests = step.send(send)
            else:
                requests = next(step)
        except StopIteration as stop:
            values[k] = stop.value
            pending.pop(k, None)
        except Exception as raised:
            errors[k] = raised
            pending.pop(k, None)
        else:
            pending[k] = requests

    try:
        for k in range(len(steps)):
            advance(k)
        while pending:
            round_ = list(pending.items())
            if len(round_) > 1 and _joined(round_, advance):
                continue
            for k, requests in round_:  # each env alone: an error goes to its own step
                try:
                    own = certify_together(requests)
                except Exception as error:
                    advance(k, error=error)
                else:
                    advance(k, send=own)
    except BaseException:
        for k in list(pending):
            steps[k].close()
        raise
    for error in errors:
        if error is not None:
            raise error
    return values


def _joined(round_: list[tuple[int, list[CertifyRequest]]],
            advance: Callable[..., None]) -> bool:
    """Certify the requests of every env of ``round_`` in one call and send each env its
    results; ``False`` (every filter restored to its state before the call) if the call
    raised, so that each env is certified alone."""
    joined = [request for _, requests in round_ for request in requests]
    snapshots = [request[0].snapshot() for request in joined]
    try:
        results = certify_together(joined)
    except Exception:
        for request, snapshot in zip(joined, snapshots, strict=True):
            request[0].restore(snapshot)
        return False
    start = 0
    for k, requests in round_:
        advance(k, send=results[start:start + len(requests)])
        start += len(requests)
    return True
