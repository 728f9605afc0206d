"""Every wrong command-line input is answered with one line ``pcc: ...`` and exit status 2, and
the JSON output is strict (issue 13's CLI items)."""

from __future__ import annotations

import dataclasses
import json

import pytest

from pcc.cli import build_parser, main
from safety_filter.config import FilterConfig


def _refuses(capsys, *argv: str, match: str) -> None:
    assert main(list(argv)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("pcc: "), err
    assert match in err[0], err[0]


@pytest.mark.parametrize(("argv", "match"), [
    (["swap", "--agents", "0"], "n_agents"),
    (["swap", "--epsilon", "0"], "epsilon"),
    (["swap", "--runs", "0"], "runs"),
    (["swap", "--method", "exact"], "--method"),
    (["swap", "--margin", "-1"], "margin"),
    (["swap", "--horizon", "0"], "horizon"),
    (["swap", "--mode", "nominal", "--epsilon", "0.2"], "no effect"),
    (["swap", "--env", "nonsense"], "KEY=VALUE"),
    (["swap", "--env", "n_obstacles=-1"], "n_obstacles"),
    (["swap", "--env", "no_such_field=1"], "no_such_field"),
    (["swap", "--workers", "0"], "workers"),
    (["table2", "--runs", "0"], "runs"),
    (["epsilon-sweep", "--risk-samples", "0"], "risk_samples"),
    (["evaluate", "--policy", "goal_seeking", "--episodes", "0"], "episodes"),
    (["evaluate", "--policy", "goal_seeking", "--horizon", "2.5"], "--horizon"),
    (["evaluate", "--policy", "no/such/run"], "no SB3 model"),
    (["train", "--timesteps", "0"], "timesteps"),
    (["train", "--timesteps", "-5"], "timesteps"),
    (["bench", "mpc", "--solver", "cplex"], "--solver"),
    (["evaluate", "--policy", "goal_seeking", "--seed", "-1"], "seed: must be an integer >= 0"),
    (["swap", "--seed", "-1"], "seed: must be an integer >= 0"),
    (["train", "--timesteps", "64", "--seed", "-1"], "seed: must be an integer in [0, 2**32)"),
    (["train", "--timesteps", "64", "--seed", str(2**32)], "seed: must be an integer in [0"),
    (["validity", "--samples", "0"], "unrecognized arguments"),
])
def test_invalid_values_exit_2_with_one_line(capsys, argv, match):
    _refuses(capsys, *argv, match=match)


@pytest.mark.parametrize(("argv", "match"), [
    (["evaluate", "--policy", "goal_seeking", "--out", "{file}/x.json"], "{file} is a file"),
    (["evaluate", "--policy", "goal_seeking", "--out", "{dir}"], "{dir} is a directory"),
    (["swap", "--plot", "{file}/sub/x.png"], "cannot create {file}/sub/x.png"),
    (["validity", "--plot", "{dir}"], "is a directory"),
    (["train", "--timesteps", "64", "--out", "{file}"], "{file} is not a directory"),
    (["calibrate", "--out", "{file}"], "is not a directory"),
    (["report", "--out", "{file}"], "is not a directory"),
])
def test_an_output_path_that_cannot_be_written_is_refused_before_the_run(capsys, tmp_path,
                                                                         argv, match):
    file = tmp_path / "a_file"
    file.write_text("")
    paths = {"file": str(file), "dir": str(tmp_path)}
    _refuses(capsys, *(a.format(**paths) for a in argv), match=match.format(**paths))


def test_the_top_level_parser_names_no_command_twice(capsys):
    _refuses(capsys, "no-such-command", match="argument COMMAND: invalid choice")
    assert main(["validity", "--samples", "0"]) == 2
    assert capsys.readouterr().err.startswith("pcc: unrecognized arguments: --samples 0")


def test_train_never_overwrites_a_model_without_force(capsys, tmp_path):
    (tmp_path / "model.zip").write_bytes(b"not a real model")
    _refuses(capsys, "train", "--timesteps", "64", "--out", str(tmp_path), match="--force")
    assert (tmp_path / "model.zip").read_bytes() == b"not a real model"


@pytest.mark.parametrize(("command", "excluded"), [
    (["swap"], ()), (["table2"], ("method",)), (["epsilon-sweep"], ("epsilon", "method")),
    (["evaluate"], ()), (["train"], ()), (["bench", "ppo"], ()), (["bench", "mpc"], ()),
])
def test_every_filter_field_is_an_option_of_every_filter_command(command, excluded):
    parser = build_parser()
    for name in command:
        action = next(a for a in parser._actions if a.dest in ("command", "bench_command"))
        parser = action.choices[name]
    options = {s for a in parser._actions for s in a.option_strings}
    for field in dataclasses.fields(FilterConfig):
        flag = f"--{field.name.replace('_', '-')}"
        assert (flag in options) == (field.name not in excluded), (command, flag)
    if command[0] != "bench" or command[1] == "ppo":
        assert "--env" in options


def test_swap_of_one_robot_prints_strict_json(capsys):
    assert main(["swap", "--agents", "1", "--runs", "1", "--max-steps", "3", "--risk-samples",
                 "0", "--json", "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "Infinity" not in text and "NaN" not in text

    def refuse(constant: str) -> None:
        raise AssertionError(f"non-strict JSON constant {constant}")

    result = json.loads(text, parse_constant=refuse)
    assert result["min_separation"] is None  # no pair to measure: null, not Infinity


def test_env_options_reach_the_env(capsys):
    assert main(["evaluate", "--policy", "goal_seeking", "--agents", "2", "--episodes", "1",
                 "--env", "max_steps=4", "--env", "n_obstacles=1", "--env",
                 "measurement_noise_scale=4", "--json", "--no-progress"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["env"]["env_options"] == {"max_steps": 4, "n_obstacles": 1,
                                            "measurement_noise_scale": 4}
    assert result["mean_episode_length"] <= 4


def test_cli_model_and_scenario_choices_are_the_library_names():
    from pcc import options
    from pcc_envs.config import SCENARIO_NAMES
    from pcc_envs.models import MODEL_NAMES

    assert set(options.MODELS) == set(MODEL_NAMES)
    assert set(options.SCENARIOS) == set(SCENARIO_NAMES)
