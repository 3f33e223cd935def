"""The package as ROS 2 sees it: `ros2 run flexmpc_ros <exe>` after pip, colcon and the editable
install, package.xml's dependencies, the default parameters file.

ros2cli is not installable from the registries; `ros2 run PKG EXE` is
``ament_index_python.get_package_prefix(PKG)`` and then ``<prefix>/lib/PKG/EXE``
(ros2pkg's ``get_executable_paths``), and :func:`_ros2_run_path` does exactly that.
"""
from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from flexmpc_ros.ros import ament, launch

ROOT = Path(__file__).resolve().parents[1]
PKG = "flexmpc_ros"
NODE_EXES = ("plant_node", "observer_node", "controller_node", "pid_node", "observer_controller")
TOL = {
    "start_s": 60.0,      # one executable from start to its answer (2-core shared host)
    "build_s": 240.0,     # pip / colcon build of the package
}


def _source_copy(tmp: Path) -> Path:
    """The tracked and new files of the work tree (what a clone has), without build output."""
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT,
                           check=True, capture_output=True, text=True).stdout.split()
    dst = tmp / "src" / PKG
    for f in files:
        s = ROOT / f
        if s.is_file() and not f.startswith("bags/"):
            (dst / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(s, dst / f)
    return dst


def _site_packages(prefix: Path) -> Path:
    v = f"python{sys.version_info.major}.{sys.version_info.minor}"
    return prefix / "lib" / v / "site-packages"


def _env(prefix: Path, domain_id: int) -> dict[str, str]:
    """What sourcing the prefix's setup (colcon) or a prefix install gives: the ament index and
    the package's Python files; this interpreter's environment for the rest."""
    env = launch.child_env(domain_id)
    env["AMENT_PREFIX_PATH"] = str(prefix)
    env["PYTHONPATH"] = str(_site_packages(prefix))
    return env


def _ros2_run_path(exe: str, env: dict[str, str]) -> Path:
    """`ros2 run flexmpc_ros EXE`'s lookup, in a process with the environment ``env``."""
    code = ("import sys; from ament_index_python.packages import get_package_prefix; "
            f"print(get_package_prefix({PKG!r}))")
    prefix = subprocess.run([sys.executable, "-c", code], env=env, check=True,
                            capture_output=True, text=True).stdout.strip()
    path = Path(prefix) / "lib" / PKG / exe
    assert path.is_file() and os.access(path, os.X_OK), f"{path}: not an executable file"
    return path


def _check_share(prefix: Path) -> None:
    marker = prefix / "share/ament_index/resource_index/packages" / PKG
    assert marker.is_file()
    share = prefix / "share" / PKG
    assert (share / "package.xml").read_bytes() == (ROOT / "package.xml").read_bytes()
    assert (share / "params.yaml").read_text() == ament.default_params_text()
    assert sorted(p.name for p in (prefix / "lib" / PKG).iterdir()) == sorted(ament.EXECUTABLES)


def _check_executables(prefix: Path, exes) -> dict[str, float]:
    """Start each executable through the lookup; return its time to answer [s].

    ``flexmpc --help`` prints its usage. A node gets the installed params.yaml and then an
    invalid ``mode``: it reaches its parameter checks (so the launcher ran the console script,
    the entry point its ``main``, rcl read the parameters file) and exits nonzero naming the
    node and the parameter, before it compiles any kernel. The recorder starts for real with
    the parameters file and stops on SIGINT, status 0, its recording complete.
    """
    params = prefix / "share" / PKG / "params.yaml"
    times = {}
    with launch.lease_domain() as lease:
        env = _env(prefix, lease.domain_id)
        procs = {}
        for exe in exes:
            path = _ros2_run_path(exe, env)
            if exe == "flexmpc":
                argv = [str(path), "--help"]
            elif exe == "recorder_node":
                argv = [str(path), "--ros-args", "--params-file", str(params),
                        "-p", f"path:={prefix / 'rec.mcap'}"]
            else:
                argv = [str(path), "--ros-args", "--params-file", str(params),
                        "-p", "mode:=bogus"]
            procs[exe] = (time.monotonic(), subprocess.Popen(
                argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                start_new_session=True))
        try:
            for exe, (t0, p) in procs.items():
                if exe == "recorder_node":
                    out = _wait_for_line(p, "recording 7 topics", TOL["start_s"])
                    times[exe] = time.monotonic() - t0
                    p.send_signal(signal.SIGINT)
                    rest, _ = p.communicate(timeout=TOL["start_s"])
                    assert p.returncode == 0, out + rest
                    from flexmpc_ros.recording.reader import read_run
                    assert not read_run(prefix / "rec.mcap").truncated
                    continue
                out, _ = p.communicate(timeout=TOL["start_s"])
                times[exe] = time.monotonic() - t0
                if exe == "flexmpc":
                    assert p.returncode == 0 and "usage: flexmpc" in out, out
                else:
                    assert p.returncode == 1, out
                    assert f"{exe}: cannot start" in out and "mode must be one of" in out, out
        finally:
            for _t0, p in procs.values():
                if p.poll() is None:
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait()
    return times


def _wait_for_line(p: subprocess.Popen, text: str, timeout_s: float) -> str:
    t_end = time.monotonic() + timeout_s
    lines = []
    while time.monotonic() < t_end:
        line = p.stdout.readline()
        if not line:
            break
        lines.append(line)
        if text in line:
            return "".join(lines)
    raise AssertionError(f"no {text!r} within {timeout_s} s: {''.join(lines)}")


# ---------------------------------------------------------------------------------------------
def test_executables_are_the_console_scripts_and_have_launchers():
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert tuple(scripts) == ament.EXECUTABLES
    for exe in ament.EXECUTABLES:
        f = ROOT / "resource" / "lib" / exe
        assert f.read_text() == ament.LAUNCHER and os.access(f, os.X_OK)
    assert (ROOT / "config" / "params.yaml").read_text() == ament.default_params_text(), (
        "config/params.yaml is stale: python -m flexmpc_ros.ros.ament params > "
        "config/params.yaml")


def test_default_params_file_gives_every_node_declared_parameters_of_their_types():
    # YAML 1.1 scalars as rcl's parser types them (a float needs a dot: 1.0e-05, not 1e-05)
    import yaml

    kinds = {bool: "bool", int: "int", float: "float", str: "str"}
    doc = yaml.safe_load((ROOT / "config" / "params.yaml").read_text())
    assert sorted(doc) == sorted(f"/**/{n}" for n in launch.NODES)
    for node in launch.NODES:
        got = doc[f"/**/{node}"]["ros__parameters"]
        declared = launch.declared_parameters(node) | {"use_sim_time": "bool"}
        for name, v in got.items():
            assert name in declared, f"{node}: {name} is not a parameter of the node"
            assert kinds[type(v)] == declared[name], (
                f"{node}.{name}: {v!r} is {kinds[type(v)]}, not {declared[name]}")
    assert doc["/**/recorder"]["ros__parameters"]["path"] == ament.DEFAULT_BAG
    assert "start" not in doc["/**/plant"]["ros__parameters"]  # auto: no trigger needed


def test_package_xml_lists_what_the_code_imports():
    root = ET.parse(ROOT / "package.xml").getroot()
    deps = {e.text for e in root if e.tag.endswith("depend")}
    ros_imports = set()
    for f in (ROOT / "flexmpc_ros").rglob("*.py"):
        for m in re.finditer(r"^\s*(?:from|import) (\w+)", f.read_text(), re.M):
            ros_imports.add(m.group(1))
    ros_pkgs = {"rclpy", "sensor_msgs", "diagnostic_msgs", "rosgraph_msgs", "std_srvs",
                "builtin_interfaces", "std_msgs", "rcl_interfaces", "ament_index_python",
                "geometry_msgs", "rmw_fastrtps_cpp"}
    missing = {m for m in ros_imports & ros_pkgs if m not in deps}
    assert not missing, f"package.xml lacks {sorted(missing)}"
    # the Python dependencies of pyproject.toml as rosdep keys
    for key in ("python3-numpy", "python3-scipy", "python3-matplotlib", "python3-numba",
                "python3-osqp-pip", "python3-mcap-pip", "python3-mcap-ros2-support-pip"):
        assert key in deps, key


def test_no_private_modules_of_other_packages_are_imported():
    pat = re.compile(r"^\s*(?:from|import) ((?!flexmpc_ros)\w+(?:\.\w+)*)", re.M)
    for f in [*(ROOT / "flexmpc_ros").rglob("*.py"), *(ROOT / "tests").rglob("*.py")]:
        for m in pat.finditer(f.read_text()):
            parts = m.group(1).split(".")
            assert not any(p.startswith("_") and p != "__future__" for p in parts), (
                f"{f.relative_to(ROOT)} imports {m.group(1)}")


@pytest.mark.slow
def test_ros2_run_after_colcon_build(tmp_path):
    """colcon build (colcon-common-extensions from PyPI, this interpreter's setuptools: the
    dev extras pin Ubuntu Noble's 68.1.2, older than the 77 that knows ``license``
    expressions)."""
    from importlib.metadata import version

    print(f"setuptools {version('setuptools')}")
    src = _source_copy(tmp_path)
    colcon = Path(sys.executable).with_name("colcon")
    t0 = time.monotonic()
    r = subprocess.run(
        [str(colcon), "--log-base", str(tmp_path / "log"), "build", "--base-paths", str(src),
         "--build-base", str(tmp_path / "build"), "--install-base", str(tmp_path / "install"),
         "--merge-install"],
        cwd=tmp_path, capture_output=True, text=True, timeout=TOL["build_s"])
    build_s = time.monotonic() - t0
    assert r.returncode == 0, r.stdout + r.stderr
    prefix = tmp_path / "install"
    _check_share(prefix)
    times = _check_executables(prefix, ament.EXECUTABLES)
    print(f"colcon build {build_s:.1f} s; answers [s]: "
          + ", ".join(f"{k} {v:.1f}" for k, v in times.items()))


@pytest.mark.slow
def test_ros2_run_after_pip_install_into_a_prefix(tmp_path):
    """pip install . (isolated build: the newest setuptools) into a prefix."""
    src = _source_copy(tmp_path)
    prefix = tmp_path / "prefix"
    t0 = time.monotonic()
    # --ignore-installed: else pip uninstalls this environment's flexmpc_ros first
    r = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps",
                        "--ignore-installed", "--prefix", str(prefix), str(src)],
                       capture_output=True, text=True, timeout=TOL["build_s"])
    build_s = time.monotonic() - t0
    assert r.returncode == 0, r.stdout + r.stderr
    _check_share(prefix)
    times = _check_executables(prefix, ("flexmpc", "plant_node"))
    print(f"pip install {build_s:.1f} s; answers [s]: "
          + ", ".join(f"{k} {v:.1f}" for k, v in times.items()))


def test_ros2_run_in_the_editable_install_of_the_makefile():
    """``make venv`` registers .venv in the ament index; its activate script puts .venv on
    AMENT_PREFIX_PATH."""
    venv = Path(sys.prefix)
    if not (venv / ".installed").exists():
        pytest.skip(f"{venv} is not the Makefile's virtual environment")
    _check_share(venv)
    activate = (venv / "bin" / "activate").read_text()
    assert 'AMENT_PREFIX_PATH="$VIRTUAL_ENV' in activate
    env = dict(os.environ, AMENT_PREFIX_PATH=str(venv))
    env.pop("PYTHONPATH", None)
    with launch.lease_domain() as lease:
        env.update(launch.child_env(lease.domain_id), AMENT_PREFIX_PATH=str(venv))
        path = _ros2_run_path("pid_node", env)
        r = subprocess.run([str(path), "--ros-args", "-p", "mode:=bogus"], env=env,
                           capture_output=True, text=True, timeout=TOL["start_s"])
    assert r.returncode == 1 and "pid_node: cannot start" in r.stderr, r.stderr


def test_register_writes_the_data_files_and_names_a_missing_source(tmp_path):
    written = ament.register(tmp_path / "pfx")
    assert len(written) == 3 + len(ament.EXECUTABLES)
    _check_share(tmp_path / "pfx")
    with pytest.raises(FileNotFoundError, match="register needs the source tree"):
        ament.register(tmp_path / "pfx2", root=tmp_path)
