"""The CLI: every sub-command loads and tells the truth in --help; config errors name the line."""
import os

import pytest

from cell.cli import COMMANDS, build_parser, main


def subcommand_names():
    parser = build_parser()
    action = next(a for a in parser._actions if a.dest == "command")
    return sorted(action.choices)


def test_every_command_module_registers():
    assert len(subcommand_names()) == len(COMMANDS)


@pytest.mark.parametrize("name", subcommand_names())
def test_help_of_every_command(name, capsys):
    with pytest.raises(SystemExit) as info:
        main([name, "--help"])
    assert info.value.code == 0
    assert len(capsys.readouterr().out) > 100


def test_config_example_round_trips_and_errors_name_the_line(tmp_path, capsys):
    path = tmp_path / "cell.toml"
    assert main(["config", "--example", "--out", str(path)]) == 0
    assert main(["config", "--check", str(path)]) == 0
    path.write_text(path.read_text().replace("hover_height_mm = 60.0", "hover_height_mm = -5"))
    assert main(["config", "--check", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"{path}:" in err and "hover_height_mm" in err


def test_sim_controller_takes_its_options_and_refuses_unknown_ones(capsys):
    policy = os.sched_getscheduler(0), os.sched_getparam(0)
    assert main(["sim-controller", "--idle-timeout", "0.5"]) == 0      # serves, then exits idle
    assert "UR-SIM-CONTROLLER EXIT idle" in capsys.readouterr().out
    # served in-process, it must leave this thread's scheduling as it was: left under SCHED_FIFO
    # 85 (as root), every later test's threads and controllers inherited it, and its busy main
    # thread preempted the servoJ streams of the loopback tests that ran after it
    assert (os.sched_getscheduler(0), os.sched_getparam(0)) == policy
    with pytest.raises(SystemExit) as info:
        main(["sim-controller", "--idle-timout", "5"])
    assert info.value.code == 2 and "--idle-timout" in capsys.readouterr().err


def test_sim_refuses_a_requested_class_the_inventory_lacks_before_any_work(tmp_path, capsys):
    runs = tmp_path / "runs"
    assert main(["sim", "--policy", "requested_class", "--request", "nut_q", "--runs-dir", str(runs)]) == 2
    err = capsys.readouterr().err
    assert "--request: class 'nut_q' is not in the inventory" in err and "did you mean" in err
    assert main(["sim", "--request", "nut_b", "--runs-dir", str(runs)]) == 2      # would be ignored
    assert "only with --policy requested_class" in capsys.readouterr().err
    assert not runs.exists()
