"""The scenario the realtime ROS 2 graph runs (sim.closedloop.realtime_graph_scenario), without
ROS: one period of transport delay for the MPC, the delay-robust PID tuning."""
from dataclasses import replace

from flexmpc_ros.sim.closedloop import (
    Scenario,
    default_mpc_config,
    realtime_graph_scenario,
    realtime_pid_config,
)


def test_the_mpc_predicts_with_one_period_of_delay():
    sc = realtime_graph_scenario(Scenario(controller="mpc"))
    assert sc.mpc == replace(Scenario(controller="mpc").mpc_config(), delay_steps=1)
    tuned = replace(default_mpc_config(), w_u10=2e3)
    sc = realtime_graph_scenario(Scenario(controller="mpc", mpc=tuned))
    assert sc.mpc == replace(tuned, delay_steps=1)


def test_a_delay_the_user_set_stays():
    base = Scenario(controller="mpc", mpc=replace(default_mpc_config(), delay_steps=0))
    assert realtime_graph_scenario(base, keep_mpc_delay=True) == base


def test_the_default_pid_gets_the_delay_robust_tuning():
    assert realtime_graph_scenario(Scenario(controller="pid")).pid == realtime_pid_config()


def test_a_pid_the_user_tuned_stays():
    base = Scenario(controller="pid")
    assert realtime_graph_scenario(base, keep_pid=True) == base
    given = replace(base, pid=replace(realtime_pid_config(), kp=1.0))
    assert realtime_graph_scenario(given) == given


def test_other_controllers_are_left_alone():
    base = Scenario(controller="none")
    assert realtime_graph_scenario(base) == base
