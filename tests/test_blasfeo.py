"""``PCC_BLASFEO``: HPIPM on a BLASFEO given by the user (``safety_filter.blasfeo``).

Each case runs in a fresh interpreter, as the library is chosen once per process. With a copy
of CasADi's own BLASFEO given, the plans must be bit for bit those of the default while the
copy, not CasADi's file, is mapped; bad libraries and a too-late setting must stop with a
``ValueError`` naming the variable (``pcc: ...``, exit 2 on the CLI). ``PCC_TEST_BLASFEO`` may
name a BLASFEO built for the CPU, which is then checked against the default to round-off.
"""

import json
import os
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from safety_filter import blasfeo

_CASADI_BLASFEO = (Path(ca.__file__).resolve().parent / "libblasfeo.so.0").resolve()

_SWAP = textwrap.dedent("""
    import json
    import pcc_envs
    from agents.goal_seeking import GoalSeeking
    from safety_filter import blasfeo
    from safety_filter.wrappers import SafetyFilterWrapper

    plans = []
    for model, n in (("unicycle", 4), ("quadrotor", 3)):
        env = SafetyFilterWrapper(pcc_envs.parallel_env(model=model, n_agents=n,
                                                        scenario="swap", max_steps=6))
        policy = GoalSeeking(keep_right=0.5)
        obs, _ = env.reset(seed=5)
        while env.agents:
            obs, _, _, _, infos = env.step(policy.act(obs, env))
            plans += [infos[a]["filter"]["plan_inputs"].tolist() for a in sorted(infos)]
    maps = sorted({path for path in (line.split()[-1] for line in open("/proc/self/maps"))
                   if path.rsplit("/", 1)[-1].startswith("libblasfeo")})
    print(json.dumps({"in_use": blasfeo.in_use(), "plans": plans, "maps": maps}))
""")


def _run(code: str, tmp_path: Path, library: str | Path | None,
         check: bool = True) -> subprocess.CompletedProcess:
    env = {**os.environ, "PCC_CACHE_DIR": str(tmp_path / "cache"), "PCC_CODEGEN": "0"}
    env.pop(blasfeo.ENV_VAR, None)
    if library is not None:
        env[blasfeo.ENV_VAR] = str(library)
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=env, check=check, timeout=600)


def _swap(tmp_path: Path, library: str | Path | None) -> dict:
    return json.loads(_run(_SWAP, tmp_path, library).stdout)


@pytest.fixture
def casadi_copy(tmp_path) -> Path:
    """A copy of CasADi's own BLASFEO, outside CasADi's directory."""
    copy = tmp_path / "mine" / "libblasfeo_copy.so"
    copy.parent.mkdir()
    shutil.copyfile(_CASADI_BLASFEO, copy)
    return copy


pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux only")


def test_unset_runs_on_casadis_blasfeo(tmp_path):
    result = _swap(tmp_path, None)
    assert result["in_use"] == "casadi"
    assert result["maps"] == [str(_CASADI_BLASFEO)]


def test_given_library_is_the_one_hpipm_runs_on_with_the_same_plans(tmp_path, casadi_copy):
    default, given = _swap(tmp_path, None), _swap(tmp_path, casadi_copy)
    assert given["in_use"] == str(casadi_copy)
    (mapped,) = given["maps"]  # CasADi's own BLASFEO is not loaded at all
    assert Path(mapped).parent.parent == tmp_path / "cache" / "blasfeo"
    assert Path(mapped).read_bytes() == casadi_copy.read_bytes()
    assert given["plans"] == default["plans"]  # the same code: the same numbers, bit for bit
    assert len(default["plans"]) == 6 * (4 + 3)
    again = _swap(tmp_path, casadi_copy)  # the overlay is reused
    assert again["maps"] == given["maps"] and again["plans"] == default["plans"]


def test_check_qp_matches_its_exact_solution():
    assert blasfeo._check_error() <= 1e-12


def test_missing_file_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setenv(blasfeo.ENV_VAR, str(tmp_path / "nope.so"))
    with pytest.raises(ValueError, match="PCC_BLASFEO: no such file: .*nope.so"):
        blasfeo.configured()
    monkeypatch.setenv(blasfeo.ENV_VAR, "  ")
    assert blasfeo.configured() is None


_USE = "from safety_filter import blasfeo\nblasfeo.in_use()\n"


@pytest.mark.parametrize("content, message", [
    ("text", "does not load as a shared library"),
    ("library", "lacks BLASFEO functions that CasADi's HPIPM calls: .*undefined symbol"),
])
def test_bad_library_is_a_clear_error(tmp_path, content, message):
    path = tmp_path / "libfake.so"
    if content == "text":
        path.write_text("not a library\n")
    else:
        compiler = shutil.which("gcc") or shutil.which("cc")
        if compiler is None:
            pytest.skip("no C compiler to build a stand-in library")
        source = tmp_path / "fake.c"
        source.write_text("int pcc_fake(void) { return 0; }\n")
        subprocess.run([compiler, "-shared", "-fPIC", str(source), "-o", str(path)], check=True)
    result = _run(_USE, tmp_path, path, check=False)
    assert result.returncode != 0
    assert "ValueError: PCC_BLASFEO: " in result.stderr
    last = result.stderr.strip().splitlines()[-1]
    assert re.search(message, last), last


def test_incompatible_library_is_refused(tmp_path, casadi_copy):
    code = ("from safety_filter import blasfeo\nblasfeo._check_error = lambda: 0.5\n"
            "blasfeo.in_use()\n")
    result = _run(code, tmp_path, casadi_copy, check=False)
    assert result.returncode != 0
    assert "misses the exact solution of a test QP by 0.5" in result.stderr


def test_unusable_cache_directory_is_a_clear_error(tmp_path, casadi_copy):
    (tmp_path / "cache").write_text("a file where the cache directory should be\n")
    result = _run(_USE, tmp_path, casadi_copy, check=False)
    assert result.returncode != 0
    assert "ValueError: PCC_BLASFEO: cannot place the libraries in " in result.stderr


def test_setting_it_after_hpipm_was_loaded_is_refused(tmp_path, casadi_copy):
    code = textwrap.dedent(f"""
        import os
        import casadi as ca
        ca.conic("q", "hpipm", {{"h": ca.Sparsity.dense(1, 1), "a": ca.Sparsity(0, 1)}},
                 {{"N": 0, "nx": [1], "nu": [0], "ng": [0]}})
        os.environ["PCC_BLASFEO"] = {str(casadi_copy)!r}
        from safety_filter import blasfeo
        blasfeo.in_use()
    """)
    result = _run(code, tmp_path, None, check=False)
    assert result.returncode != 0
    assert "CasADi's own HPIPM or BLASFEO is already loaded in this process" in result.stderr


def test_cli_answers_pcc_and_exit_2(tmp_path):
    env = {**os.environ, "PCC_CACHE_DIR": str(tmp_path / "cache"),
           blasfeo.ENV_VAR: str(tmp_path / "missing.so")}
    result = subprocess.run(
        [sys.executable, "-m", "pcc", "swap", "--model", "unicycle", "--agents", "2", "--runs",
         "1", "--no-progress"], capture_output=True, text=True, env=env, timeout=600)
    assert result.returncode == 2, result.stderr
    assert result.stderr.startswith("pcc: PCC_BLASFEO: no such file: ")
    assert "Traceback" not in result.stderr


@pytest.mark.skipif(not os.environ.get("PCC_TEST_BLASFEO"),
                    reason="PCC_TEST_BLASFEO names no BLASFEO built for this CPU")
def test_cpu_built_blasfeo_agrees_to_round_off(tmp_path):
    default = _swap(tmp_path, None)
    fast = _swap(tmp_path, os.environ["PCC_TEST_BLASFEO"])
    assert fast["in_use"] == str(Path(os.environ["PCC_TEST_BLASFEO"]).resolve())
    n_unicycle = 6 * 4  # the unicycle swap's plans; the quadrotor's amplify round-off
    gap = np.max(np.abs(np.array(fast["plans"][:n_unicycle])
                        - np.array(default["plans"][:n_unicycle])))
    assert gap <= 1e-6
