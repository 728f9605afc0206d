"""C code generation of CasADi functions: built once and cached, the interpreted function as
fallback (disabled, no compiler, compiler error), concurrent builds, MPC plans that do not
depend on whether the QP data is compiled, and covariance propagations that do not depend on
whether the Riccati recursion is."""

import os
import subprocess
import sys
import textwrap

import casadi as ca
import numpy as np
import pytest

import pcc_envs
from agents.goal_seeking import GoalSeeking
from pcc_envs import codegen, ekf, models
from pcc_envs.models import quadrotor, unicycle
from safety_filter import mpc
from safety_filter.wrappers import SafetyFilterWrapper


def _function(name: str = "pcc_test_square") -> ca.Function:
    x, y = ca.SX.sym("x", 3), ca.SX.sym("y", 2)
    return ca.Function(name, [x, y], [ca.vertcat(x**2 * y[0], ca.sin(y)), ca.dot(x, x) + y[1]])


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("PCC_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("PCC_CODEGEN", "sync")
    monkeypatch.delenv("CC", raising=False)
    return tmp_path / "codegen"


def _values(function: ca.Function) -> list[np.ndarray]:
    out = function(ca.DM([0.3, -1.2, 2.0]), ca.DM([0.7, -0.1]))
    return [np.asarray(value).ravel() for value in out]


@pytest.mark.skipif(codegen.compiler() is None, reason="no C compiler")
def test_built_once_then_cached_and_equal(cache):
    function = _function()
    first = codegen.build(function)
    assert first.reason == "built" and first.ready and first.build_seconds > 0
    assert [p.name for p in cache.iterdir()] == [first.library.name]  # no temporaries left
    second = codegen.build(function)
    assert second.reason == "cached" and second.library == first.library
    for want, got in zip(_values(function), _values(second.poll()), strict=True):
        np.testing.assert_array_equal(got, want)


@pytest.mark.skipif(codegen.compiler() is None, reason="no C compiler")
def test_background_build_switches_when_ready(cache, monkeypatch):
    monkeypatch.setenv("PCC_CODEGEN", "1")
    result = codegen.build(_function("pcc_test_background"))
    assert result.reason == "pending" and not result.ready
    assert result.wait() is not None and result.reason == "built"


def test_disabled_and_missing_compiler_fall_back(cache, monkeypatch):
    monkeypatch.setenv("PCC_CODEGEN", "0")
    off = codegen.build(_function())
    assert off.reason == "off" and off.poll() is None and off.library is None
    monkeypatch.setenv("PCC_CODEGEN", "sync")
    monkeypatch.setenv("CC", "/nonexistent/cc")
    missing = codegen.build(_function())
    assert missing.reason == "no C compiler found" and missing.poll() is None


def test_small_functions_are_not_compiled(cache):
    function = _function()
    small = codegen.build(function, min_instructions=function.n_instructions() + 1)
    assert small.reason == "small" and small.poll() is None and not cache.exists()


def test_compiler_error_falls_back(cache, monkeypatch):
    monkeypatch.setenv("CC", "false")  # a "compiler" that always fails
    result = codegen.build(_function("pcc_test_failing"))
    assert result.poll() is None and not result.ready
    assert result.reason.startswith("compiler failed")
    assert not list(cache.glob("*.so")) and not list(cache.glob("*.lock"))


@pytest.mark.skipif(codegen.compiler() is None, reason="no C compiler")
def test_concurrent_builds_of_the_same_function(cache):
    script = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {os.getcwd()!r})
        sys.path.insert(0, {os.path.dirname(__file__)!r})
        from test_codegen import _function
        from pcc_envs import codegen
        result = codegen.build(_function("pcc_test_concurrent"))
        print(result.reason, result.ready)
    """)
    env = {**os.environ, "PCC_CACHE_DIR": str(cache.parent), "PCC_CODEGEN": "sync"}
    processes = [subprocess.Popen([sys.executable, "-c", script], env=env, text=True,
                                  stdout=subprocess.PIPE) for _ in range(3)]
    outputs = [process.communicate(timeout=300)[0].split() for process in processes]
    assert all(process.returncode == 0 for process in processes)
    assert all(output[1] == "True" for output in outputs), outputs
    assert sorted(output[0] for output in outputs).count("built") <= 3
    assert len(list(cache.glob("*.so"))) == 1 and not list(cache.glob("tmp_*"))


def _recorded_problems(model: str, n_agents: int, horizon: int, steps: int) -> tuple[tuple, list]:
    env = SafetyFilterWrapper(pcc_envs.parallel_env(model=model, n_agents=n_agents,
                                                    scenario="swap"), horizon=horizon)
    policy = GoalSeeking(keep_right=0.5)
    observations, _ = env.reset(seed=0)
    problems = []
    for _ in range(steps):
        observations, *_ = env.step(policy.act(observations, env))
        problems += [env.filters[agent].last_problem for agent in env.agents]
    solver = env.filters[env.possible_agents[0]].mpc
    return (solver.model, solver.horizon, solver.max_neighbours), problems


@pytest.mark.skipif(codegen.compiler() is None, reason="no C compiler")
@pytest.mark.parametrize("model, n_agents, horizon, steps",
                         [("unicycle", 3, 10, 15), ("quadrotor", 2, 4, 8)])
def test_compiled_qp_data_gives_the_same_plans(cache, monkeypatch, model, n_agents, horizon,
                                               steps):
    """Recorded closed-loop problems solved with the interpreted and the compiled QP data
    (small horizons: the compiler's time grows with the problem)."""
    arguments, problems = _recorded_problems(model, n_agents, horizon, steps)
    monkeypatch.setattr(mpc, "_CODEGEN_MIN_INSTRUCTIONS", 0)  # compile even these small ones
    solvers = {}
    for how in ("0", "sync"):
        monkeypatch.setenv("PCC_CODEGEN", how)
        solver = mpc.ChanceConstrainedMPC(*arguments)
        solver._problem = mpc._build(*arguments, "hpipm")  # not the shared cache
        solvers[how] = solver
    assert not solvers["0"]._problem.rti.compiled and solvers["sync"]._problem.rti.compiled
    for problem in problems:
        interpreted, compiled = (solvers[how].solve(problem) for how in ("0", "sync"))
        assert interpreted.success == compiled.success
        for field in ("states", "inputs", "slacks", "multipliers", "jacobians"):
            np.testing.assert_allclose(getattr(compiled, field), getattr(interpreted, field),
                                       rtol=0, atol=1e-9, err_msg=field)


@pytest.mark.skipif(codegen.compiler() is None, reason="no C compiler")
@pytest.mark.parametrize("model, steps", [(unicycle(), 10), (quadrotor(), 3)],
                         ids=["unicycle", "quadrotor"])
@pytest.mark.parametrize("measured", [False, True])
def test_compiled_covariance_propagation_gives_the_same_numbers(cache, monkeypatch, model,
                                                                steps, measured):
    """``propagate_covariances`` with the Riccati recursion compiled and interpreted, bit for
    bit: robots on the template's function and on the dense one, open loop and with the
    measurement updates (a short quadrotor horizon: the compiler's time grows with it)."""
    monkeypatch.setattr(ekf, "_CODEGEN_MIN_INSTRUCTIONS", 0)
    nx, template = model.state_dim, model.jacobian_template
    rng = np.random.default_rng(3)
    robots = 3
    jacobians = np.where(np.isnan(template), rng.normal(0.0, 0.3, (robots, steps, nx, nx)),
                         template)
    jacobians[2, 0, nx - 1, 0] = 0.25  # robot 2 breaks a constant entry: the dense function
    a = rng.normal(size=(robots, nx, nx))
    covs = 0.01 * a @ np.swapaxes(a, -1, -2) + 1e-3 * np.eye(nx)
    q = np.array([np.diag(rng.uniform(1e-5, 1e-4, nx)) for _ in range(robots)])
    nz = len(model.measurement_indices)
    noise = (model.measurement_indices, np.array([np.diag(rng.uniform(1e-4, 1e-3, nz))
                                                  for _ in range(robots)]))
    results = {}
    for how in ("0", "sync"):
        monkeypatch.setenv("PCC_CODEGEN", how)
        ekf._build.cache_clear()
        ekf._mapped.cache_clear()
        try:
            results[how] = ekf.propagate_covariances(covs, jacobians, q,
                                                     noise if measured else None, template)
            indices = noise[0] if measured else None
            used = [ekf._riccati(nx, steps, indices, key, count)
                    is ekf._mapped(nx, steps, indices, key, count, how == "sync")
                    for key, count in ((template.tobytes(), robots - 1), (None, 1))]
        finally:
            ekf._build.cache_clear()
            ekf._mapped.cache_clear()
        assert used == [True, True]  # the compiled functions with "sync", else interpreted
    np.testing.assert_array_equal(results["sync"], results["0"])


@pytest.mark.skipif(codegen.compiler() is None, reason="no C compiler")
def test_compiled_model_functions_give_the_same_numbers(cache, monkeypatch):
    """The quadrotor's batched step, Jacobians and EKF transition evaluated from their
    compiled libraries and interpreted, bit for bit."""
    rng = np.random.default_rng(4)
    level = np.array([0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # unit quaternion
    x = level + rng.normal(0.0, 0.1, (5, 10))
    u = np.array([9.81, 0.0, 0.0, 0.0]) + rng.normal(0.0, 0.3, (5, 4))
    evaluated: list[str] = []  # the class of every function a batch evaluator is built on
    built = models._BatchEvaluator.__init__

    def record(self, function, n):
        evaluated.append(function.class_name())
        built(self, function, n)

    monkeypatch.setattr(models._BatchEvaluator, "__init__", record)
    values = {}
    for how in ("0", "sync"):
        monkeypatch.setenv("PCC_CODEGEN", how)
        evaluated.clear()
        model = quadrotor()  # its evaluators are built at first use, with this setting
        values[how] = [model.step_batch(x, u), *model.jacobians_batch(x, u),
                       *model.step_with_jacobian_batch(x, u)]
        compiled = "External" if how == "sync" else "SXFunction"
        assert evaluated == ["SXFunction", compiled, compiled]  # the step is too small
    for compiled, interpreted in zip(values["sync"], values["0"], strict=True):
        np.testing.assert_array_equal(compiled, interpreted)


@pytest.mark.skipif(codegen.compiler() is None, reason="no C compiler")
def test_compiled_code_does_not_grow_like_the_horizon(cache):
    """The Riccati recursion and the MPC's QP data are built as one step's function in a
    CasADi loop (``mapaccum``, ``map``), so four times the horizon gives far less than four
    times the library (unrolled over the horizon, the quadrotor's grew with it until the rest
    of a filter step evicted them from the caches between two calls)."""
    model = quadrotor()
    nx, template = model.state_dim, model.jacobian_template.tobytes()
    measured = tuple(model.measurement_indices)
    ekf._build.cache_clear()
    try:
        recursion = [ekf._build(nx, steps, measured, template) for steps in (5, 20)]
    finally:
        ekf._build.cache_clear()
    qp_data = [mpc._build(model, horizon, 2, "hpipm").rti.build for horizon in (5, 20)]
    for short, long in (recursion, qp_data):
        assert short.reason == long.reason == "built"
        assert long.library.stat().st_size < 2.5 * short.library.stat().st_size
