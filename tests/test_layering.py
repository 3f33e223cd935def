"""The math and the recordings import and run with rclpy absent (spec/style.md item 1)."""
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent(
    """
    import importlib.abc, sys

    class Block(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path, target=None):
            if name == "rclpy" or name.startswith("rclpy."):
                raise ImportError("rclpy is blocked in this test")
            return None

    sys.meta_path.insert(0, Block())
    import flexmpc_ros.params, flexmpc_ros.model.erls, flexmpc_ros.model.plant
    import flexmpc_ros.control.observer, flexmpc_ros.control.mpc, flexmpc_ros.control.pid
    import flexmpc_ros.sim.closedloop, flexmpc_ros.sim.metrics, flexmpc_ros.sim.studies
    import flexmpc_ros.sim.loop, flexmpc_ros.analysis.replay
    import flexmpc_ros.recording.simrec, flexmpc_ros.recording.reader, flexmpc_ros.analysis.runs
    from flexmpc_ros.sim.closedloop import Scenario, simulate
    r = simulate(Scenario(controller="mpc", duration_s=0.05))
    assert r.fault is None
    math_mods = [m for m in sys.modules if m.startswith(("flexmpc_ros.model", "flexmpc_ros.control",
                                                          "flexmpc_ros.sim", "flexmpc_ros.params"))]
    print("ok", len(math_mods))
    """
)

MATH_ONLY = textwrap.dedent(
    """
    import sys
    import flexmpc_ros.sim.closedloop, flexmpc_ros.sim.studies, flexmpc_ros.sim.loop
    bad = [m for m in sys.modules
           if m.split(".")[0] in ("rclpy", "mcap", "mcap_ros2", "matplotlib")]
    assert not bad, bad
    print("ok")
    """
)


def test_math_and_recordings_run_without_rclpy():
    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("ok")


def test_math_imports_no_middleware_recording_or_plotting():
    out = subprocess.run([sys.executable, "-c", MATH_ONLY], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
