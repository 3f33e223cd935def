"""`flexmpc sweep`: study files, point keys and seeds, the store, and runs on Dask clusters.

The cluster tests run short closed loops (0.5 s simulated): an embedded LocalCluster through
the command line, and a real cluster of `dask scheduler` and two `dask worker` processes on
localhost, whose client and one of whose workers are killed with SIGKILL mid-study.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest
import yaml

from flexmpc_ros.cli import main
from flexmpc_ros.sim.closedloop import Scenario, simulate
from flexmpc_ros.sim.metrics import METRIC_KEYS
from flexmpc_ros.studies import shipped_studies
from flexmpc_ros.studies.evaluate import RESULT_COLUMNS
from flexmpc_ros.studies.points import build_scenario, derived_seed, expand, scenario_key
from flexmpc_ros.studies.spec import StudyError, load_study, parse_study
from flexmpc_ros.studies.store import ResultStore
from flexmpc_ros.studies.table import read_table

BIN = Path(sys.executable).parent
#: Columns that differ between two runs of one point (where and how fast it ran).
RUN_COLUMNS = ("cpu_s", "wall_s", "worker", "qp_solve_time_median_us", "qp_solve_time_p99_us")
#: Relative agreement of a stable point's figures between two processes. OSQP chooses how
#: often it adapts its step (rho) from the measured setup time (``adaptive_rho_interval`` 0,
#: which MpcConfig does not set), so two runs of one point may differ in the last digits of
#: the QP solutions; a stable loop keeps that difference small, a diverging one amplifies it
#: (the overshoot of L1 x1.2, E x0.8 differed by 2e-7 relative between this process and a
#: worker; by 2e-12 with the interval fixed at 25).
REL_TOL = 1e-6
TIMEOUT_S = {"cluster_up": 90.0, "sweep": 180.0, "first_result": 120.0}


def _study(tmp_path: Path, name: str, doc: dict) -> Path:
    p = tmp_path / f"{name}.yaml"
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    return p


# ------------------------------------------------------------------ study files
BAD_STUDIES = [
    ({"grid": {"L1": [1.0]}}, "study:"),
    ({"study": "x"}, "grid:"),
    ({"study": "x", "grid": {"L1": [1]}, "cases": [{"name": "a"}]}, "grid/cases:"),
    ({"study": "x", "grid": {"L9": [1.0]}}, "grid.L9: unknown parameter 'L9'"),
    ({"study": "x", "grid": {"L1": [1.0, -0.5]}}, "grid.L1[1]: plant factor L1 must be positive"),
    ({"study": "x", "grid": {"L1": [1.0, 1.0]}}, "grid.L1[1]: duplicate value"),
    ({"study": "x", "grid": {"L1": {"start": 0.8, "stop": 1.2}}}, "grid.L1.num: missing"),
    ({"study": "x", "grid": {"L1": {"start": 0.8, "stop": 1.2, "num": 0}}}, "grid.L1.num:"),
    ({"study": "x", "grid": {"E": "big"}}, "grid.E: expected a non-empty list"),
    ({"study": "x", "base": {"duration_s": "long"}, "grid": {"E": [1.0]}},
     "base.duration_s: duration_s must be a number"),
    ({"study": "x", "base": {"mpc": {"hp": 5.5}}, "grid": {"E": [1.0]}},
     "base.mpc.hp: mpc.hp must be an integer"),
    ({"study": "x", "base": {"controller": "lqr"}, "grid": {"E": [1.0]}},
     "base.controller: controller must be one of"),
    ({"study": "x", "base": {"mesh": [1, 1]}, "grid": {"E": [1.0]}}, "base.mesh: mesh must be"),
    ({"study": "x", "base": {"duration_s": -1.0}, "grid": {"E": [1.0]}},
     "grid point 0 (E=1.0): duration_s must be positive"),
    ({"study": "x", "grid": {"mpc.hp": [0]}}, "grid point 0 (mpc.hp=0): MpcConfig.hp must be >="),
    ({"study": "x", "base": {"controller": "pid"}, "grid": {"mpc.hp": [10]}},
     "grid point 0 (mpc.hp=10): mpc.hp applies to controller 'mpc'"),
    ({"study": "x", "grid": {"mesh": [[1, 1, 3]]}}, "PlantParams.n_el_follower must be even"),
    ({"study": "x", "cases": [{"name": "a"}, {"name": "a"}]}, "cases[1].name: duplicate"),
    ({"study": "x", "cases": [{"name": "a", "L1": 1.0}, {"name": "b"}]},
     "cases[1] (b): the same scenario as cases[0] (a)"),
    ({"study": "x", "cases": [{"m": 0.7}]}, "cases[0].name:"),
    ({"study": "x", "samples": {"n": 4, "axes": {"mesh": {"low": 1, "high": 2}}}},
     "samples.axes.mesh: only real-valued parameters"),
    ({"study": "x", "samples": {"n": 4, "axes": {"E": {"low": 1.2, "high": 0.8}}}},
     "samples.axes.E.high: must exceed low"),
    ({"study": "x", "grid": {"E": [1.0]}, "plots": [{"heatmap": {"x": "E", "y": "L1"}}]},
     "plots[0].heatmap.y: must name a grid axis"),
    ({"study": "x", "grid": {"E": [1.0], "L1": [1.0]},
      "plots": [{"heatmap": {"x": "E", "y": "L1", "value": "speed"}}]},
     "plots[0].heatmap.value: expected one of"),
    ({"study": "x", "grid": {"E": [1.0], "L1": [1.0], "m": [1.0]},
      "plots": [{"heatmap": {"x": "E", "y": "L1", "at": {"m": 0.5}}}]},
     "plots[0].heatmap.at.m: 0.5 is not a value of the axis"),
    ({"study": "x", "grid": {"E": [1.0]}, "colour": "red"}, "study file.colour: unknown key"),
    ({"study": "x", "base": {"E": 1.1}, "grid": {"E": [1.0]}}, "grid.E: also set in base"),
]


@pytest.mark.parametrize(("doc", "message"), BAD_STUDIES)
def test_bad_study_names_the_field(doc, message):
    with pytest.raises(StudyError) as exc:
        expand(parse_study(doc))
    assert message in str(exc.value)


def test_bad_study_file_exits_2_naming_the_field(tmp_path, capsys):
    path = _study(tmp_path, "bad", {"study": "bad", "grid": {"L1": [1.0, "x"]}})
    assert main(["sweep", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "grid.L1[1]: L1 must be a number, got 'x'" in err
    (tmp_path / "notyaml.yaml").write_text("study: [unclosed\n")
    assert main(["sweep", str(tmp_path / "notyaml.yaml")]) == 2
    assert "not valid YAML" in capsys.readouterr().err
    assert main(["sweep", str(tmp_path / "missing.yaml")]) == 2
    assert "cannot read it" in capsys.readouterr().err


def test_shipped_studies_load():
    studies = shipped_studies()
    assert {"paper_robustness", "robustness_map"} <= set(studies)
    paper = expand(load_study(studies["paper_robustness"]))
    assert len(paper) == 12 and paper[0].scenario == build_scenario({"controller": "mpc",
                                                                      "duration_s": 4.0})
    noisy = [p for p in paper if p.name == "torque_x1.3_noise"][0]
    assert noisy.scenario.seed == 0 and noisy.scenario.torque_noise_std_nm == 0.1
    rmap = load_study(studies["robustness_map"])
    pts = expand(rmap)
    assert len(pts) == 5 * 5 * 3 * 3
    ranges = {a.name: (min(a.values), max(a.values)) for a in rmap.axes}
    assert ranges == {"L1": (0.8, 1.2), "E": (0.7, 1.3), "m": (0.7, 1.3),
                      "torque_gain": (0.7, 1.3)}



def test_the_timing_studies_of_the_docs_load():
    # docs/performance.md's commands run these files
    docs = Path(__file__).resolve().parents[1] / "docs" / "studies"
    sizes = {p.stem: len(expand(load_study(p))) for p in sorted(docs.glob("*.yaml"))}
    assert sizes == {"l1_e_400": 400, "s0_cpu": 8, "speedup_24": 24}
    s0 = {p.scenario for p in expand(load_study(docs / "s0_cpu.yaml"))}
    # the same closed loop eight times: only the seed differs, and S0 has no noise
    assert len(s0) == 8 and {replace(sc, seed=0) for sc in s0} == {Scenario(duration_s=4.0)}


# ------------------------------------------------------------------ keys and seeds
def test_key_covers_the_whole_scenario_and_only_it():
    a = build_scenario({"duration_s": 0.5, "L1": 1.1})
    # the defaults written out, and a factor of 1, are the same point
    b = build_scenario({"duration_s": 0.5, "L1": 1.1, "E": 1.0, "mpc.hp": 55,
                        "controller": "mpc"})
    assert scenario_key(a) == scenario_key(b)
    for other in ({"duration_s": 0.5, "L1": 1.1, "mpc.w_u10": 2e3},
                  {"duration_s": 0.5, "L1": 1.1, "observer.q_noise_std_rad": 1e-4},
                  {"duration_s": 0.5, "L1": 1.1, "mesh": [1, 1, 4]},
                  {"duration_s": 0.5, "L1": 1.1, "replicate": 1},
                  {"duration_s": 0.6, "L1": 1.1}):
        assert scenario_key(build_scenario(other)) != scenario_key(a), other


def test_a_study_sets_the_encoder_and_the_command_delay():
    sc = build_scenario({"encoder_counts_per_turn": 65536, "command_delay_steps": 1})
    assert sc.actuator().encoder_counts_per_turn == 65536 and sc.command_delay_steps == 1
    assert scenario_key(sc) != scenario_key(build_scenario({"command_delay_steps": 1}))


def test_seeds_derived_from_the_point():
    sc = {"duration_s": 0.5, "torque_noise_std_nm": 0.1}
    s0, s1 = build_scenario(dict(sc, replicate=0)), build_scenario(dict(sc, replicate=1))
    assert s0.seed == build_scenario(sc).seed == derived_seed(Scenario(duration_s=0.5,
                                                                       torque_noise_std_nm=0.1))
    assert s0.seed != s1.seed and 0 <= s1.seed < 2**31 - 1
    assert build_scenario(dict(sc, seed=7)).seed == 7
    doc = {"study": "s", "base": {"duration_s": 0.5},
           "samples": {"n": 6, "seed": 3, "axes": {"E": {"low": 0.7, "high": 1.3}}}}
    one, two = expand(parse_study(doc)), expand(parse_study(doc))
    assert [p.key for p in one] == [p.key for p in two]
    es = sorted(dict(p.inputs)["E"] for p in one)
    # Latin hypercube: one sample in each sixth of the range
    assert [int((e - 0.7) / 0.1) for e in es] == list(range(6))


# ------------------------------------------------------------------ store
def test_store_drops_a_line_cut_by_a_kill_and_refuses_a_second_result(tmp_path):
    with ResultStore(tmp_path) as st:
        st.add("a", {"x": 1})
        st.add("b", {"x": 2})
        with pytest.raises(KeyError, match="already stored"):
            st.add("a", {"x": 3})
    path = tmp_path / "results.jsonl"
    with open(path, "ab") as fh:
        fh.write(b'{"key": "c", "row": {"x"')  # the client died mid-write
    with ResultStore(tmp_path) as st:
        assert sorted(st.rows) == ["a", "b"] and st.truncated_bytes > 0
        st.add("c", {"x": 4})
    with ResultStore(tmp_path) as st:
        assert st.rows == {"a": {"x": 1}, "b": {"x": 2}, "c": {"x": 4}} and st.duplicates == 0
    path.write_text('{"key": "a"}\n')
    with pytest.raises(ValueError, match="results.jsonl:1: not a result line"):
        ResultStore(tmp_path)


# ------------------------------------------------------------------ LocalCluster
SMALL = {
    "study": "small",
    "base": {"duration_s": 0.5},
    "grid": {"L1": [1.0, 1.2], "E": [0.8, 1.0]},
    "plots": [{"heatmap": {"x": "L1", "y": "E", "value": "settle_0p1mm_ms"}}],
}


def _assert_same_table(a: list[dict], b: list[dict]) -> None:
    assert [r["key"] for r in a] == [r["key"] for r in b]
    for ra, rb in zip(a, b, strict=True):
        assert ra["stable"] and rb["stable"], ra["key"]
        for k, v in ra.items():
            if k in RUN_COLUMNS:
                continue
            if isinstance(v, float):
                assert rb[k] == pytest.approx(v, rel=REL_TOL, abs=1e-9), (ra["key"], k)
            else:
                assert rb[k] == v, (ra["key"], k)


def test_small_sweep_on_local_cluster_then_rerun_computes_nothing(tmp_path, capsys):
    path = _study(tmp_path, "small", SMALL)
    out = tmp_path / "out"
    argv = ["sweep", str(path), "--out", str(out), "--workers", "2", "--json"]
    assert main(argv) == 0
    cap = capsys.readouterr()
    doc = json.loads(cap.out)
    assert "4/4" in cap.err and "pt/s" in cap.err  # the progress bar: done, rate (time left)
    assert doc["n_computed"] == 4 and doc["n_workers"] == 2
    rows = read_table(out / "table.parquet")
    assert [r["point"] for r in rows] == [0, 1, 2, 3]
    assert set(RESULT_COLUMNS) | {"L1", "E", "seed", "key"} <= set(rows[0])
    workers = {r["worker"] for r in rows}
    assert all(w.split(":")[1] != str(os.getpid()) for w in workers)  # ran in worker processes
    # a point of the table equals the same closed loop run here
    pt = [p for p in expand(parse_study(SMALL)) if dict(p.inputs) == {"L1": 1.0, "E": 0.8}][0]
    direct = simulate(pt.scenario).metrics
    row = [r for r in rows if r["key"] == pt.key][0]
    assert row["stable"] and direct["stable"]
    for k in METRIC_KEYS:
        assert row[k] == pytest.approx(direct[k], rel=REL_TOL), k
    assert not [r for r in rows if r["L1"] == 1.2][0]["stable"]  # the paper's unstable plant
    # with no constraint active most periods take the QP's closed form (0 OSQP iterations)
    assert row["qp_solved_fraction"] > 0.9 and row["qp_closed_form_fraction"] > 0.5
    assert row["qp_iterations_max"] >= row["qp_iterations_median"] >= 0
    assert row["max_abs_torque_nm"] <= 5.0 + 1e-9
    for name in ("heatmap_settle_0p1mm_ms_L1_E.png", "summary_settle_0p02mm_ms.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "corners fail; worst corner" in (out / "corners.md").read_text()
    # the rerun starts no cluster and computes nothing; the table is the same
    assert main(argv + ["--format", "csv"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["n_computed"] == 0 and again["n_stored_before"] == 4
    csv_rows = read_table(out / "table.csv")
    assert [r["key"] for r in csv_rows] == [r["key"] for r in rows]
    for r, c in zip(rows, csv_rows, strict=True):
        assert c["stable"] == str(r["stable"])
        for k in ("settle_1mm_ms", "settle_0p02mm_ms", "overshoot_pct"):
            assert (float(c[k]) if c[k] else None) == r[k], k  # never reached: empty cell


def test_a_session_closes_its_cluster_behind_the_caller():
    from flexmpc_ros.studies.engine import DaskSession

    session = DaskSession(n_workers=1)
    assert session.client.submit(os.getpid).result(timeout=60) != os.getpid()
    t = session.close_behind()
    t.join(timeout=60)
    assert not t.is_alive()
    assert session.client.status == "closed"
    assert session.cluster.status.name == "closed" and not session.cluster.workers


# ------------------------------------------------------------------ a real cluster
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _lines(out: Path) -> list[dict]:
    p = out / "results.jsonl"
    if not p.exists():
        return []
    return [json.loads(x) for x in p.read_text().splitlines() if x.endswith("}")]


def _wait_lines(out: Path, n: int, proc: subprocess.Popen) -> int:
    deadline = time.monotonic() + TIMEOUT_S["first_result"]
    while time.monotonic() < deadline:
        k = len(_lines(out))
        if k >= n:
            return k
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.01)
    raise AssertionError(f"no {n} results in {out} after {TIMEOUT_S['first_result']} s")


@pytest.fixture
def cluster(tmp_path):
    """`dask scheduler` and two `dask worker` processes (no nanny) on localhost ports."""
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    env = dict(os.environ)
    procs = {}

    def start(name, argv):
        log = open(tmp_path / f"{name}.log", "wb")  # noqa: SIM115 - closed with the process
        procs[name] = (subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=env,
                                        start_new_session=True), log)

    start("scheduler", [str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port",
                        str(port), "--no-dashboard"])
    for name in ("worker_a", "worker_b"):
        start(name, [str(BIN / "dask"), "worker", addr, "--nthreads", "1", "--no-nanny",
                     "--no-dashboard", "--name", name, "--host", "127.0.0.1"])
    from distributed import Client

    try:
        with Client(addr, timeout=TIMEOUT_S["cluster_up"]) as c:
            c.wait_for_workers(2, timeout=TIMEOUT_S["cluster_up"])
            pids = c.run(os.getpid)
        yield addr, procs, pids
    finally:
        for proc, log in procs.values():
            if proc.poll() is None:
                proc.kill()
            proc.wait(timeout=30)
            log.close()


def _sweep(path: Path, out: Path, addr: str) -> subprocess.Popen:
    return subprocess.Popen(
        [str(BIN / "flexmpc"), "sweep", str(path), "--out", str(out), "--scheduler", addr,
         "--no-progress", "--no-plots", "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _grid_study(tmp_path, name, values):
    return _study(tmp_path, name, {"study": name, "base": {"duration_s": 0.5},
                                   "grid": {"E": values, "torque_gain": [0.8, 1.2]}})


def test_cluster_survives_a_killed_worker_and_a_killed_client(cluster, tmp_path):
    addr, procs, pids = cluster
    # 1. the client is killed (SIGKILL) mid-study; the rerun computes only what is missing
    path = _grid_study(tmp_path, "resume", [0.7, 0.8, 0.9, 1.1])
    points = expand(load_study(path))
    out = tmp_path / "resume"
    proc = _sweep(path, out, addr)
    k = _wait_lines(out, 2, proc)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=30)
    stored = len(_lines(out))
    assert 2 <= k <= stored < len(points), "the client finished before it was killed"
    proc = _sweep(path, out, addr)
    stdout, stderr = proc.communicate(timeout=TIMEOUT_S["sweep"])
    assert proc.returncode == 0, stderr
    doc = json.loads(stdout)
    assert doc["n_stored_before"] == stored and doc["n_computed"] == len(points) - stored
    keys = [rec["key"] for rec in _lines(out)]
    assert sorted(keys) == sorted(p.key for p in points)  # every point once, none twice
    resumed = read_table(out / "table.parquet")

    # 2. the same study again in a fresh directory gives the same table
    fresh = tmp_path / "fresh"
    proc = _sweep(path, fresh, addr)
    stdout, stderr = proc.communicate(timeout=TIMEOUT_S["sweep"])
    assert proc.returncode == 0, stderr
    _assert_same_table(resumed, read_table(fresh / "table.parquet"))

    # 3. a worker is killed (SIGKILL) mid-study; Dask recomputes its points on the other
    path = _grid_study(tmp_path, "workerkill", [0.75, 0.85, 0.95, 1.05, 1.15, 1.25])
    points = expand(load_study(path))
    out = tmp_path / "workerkill"
    proc = _sweep(path, out, addr)
    k = _wait_lines(out, 1, proc)
    victim = procs["worker_a"][0]
    victim.send_signal(signal.SIGKILL)
    victim.wait(timeout=30)
    assert k < len(points)
    stdout, stderr = proc.communicate(timeout=TIMEOUT_S["sweep"])
    assert proc.returncode == 0, stderr
    assert json.loads(stdout)["n_computed"] == len(points)
    keys = [rec["key"] for rec in _lines(out)]
    assert len(keys) == len(set(keys)) == len(points)
    assert set(keys) == {p.key for p in points}
    survivor = [a for a, pid in pids.items() if pid != victim.pid]
    assert len(survivor) == 1
    workers = [rec["row"]["worker"].split(":")[1] for rec in _lines(out)]
    assert str(pids[survivor[0]]) in workers
    assert set(workers) <= {str(pid) for pid in pids.values()}


def test_unreachable_scheduler_is_an_error(tmp_path, capsys, monkeypatch):
    from flexmpc_ros.studies import engine

    path = _study(tmp_path, "u", {"study": "u", "base": {"duration_s": 0.1},
                                  "grid": {"E": [1.0]}})
    monkeypatch.setattr(engine, "CONNECT_TIMEOUT_S", 2.0)
    rc = main(["sweep", str(path), "--out", str(tmp_path / "o"), "--scheduler",
               f"tcp://127.0.0.1:{_free_port()}", "--no-progress"])
    assert rc == 1
    assert "--scheduler tcp://127.0.0.1:" in capsys.readouterr().err


def test_studies_import_no_middleware_or_plotting():
    code = ("import sys\n"
            "import flexmpc_ros.studies.engine, flexmpc_ros.studies.table\n"
            "import flexmpc_ros.studies.points, flexmpc_ros.studies.spec\n"
            "bad = [m for m in sys.modules if m.split('.')[0] in ('rclpy', 'matplotlib')]\n"
            "assert not bad, bad\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr


def test_true_plant_mesh_differs_from_the_model():
    nominal = simulate(Scenario(duration_s=0.02))
    fine = simulate(Scenario(duration_s=0.02, plant_mesh=(2, 2, 4)))
    assert fine.x.shape[1] > nominal.x.shape[1]  # more elastic coordinates in the plant only
    assert fine.x_hat.shape == nominal.x_hat.shape  # the observer keeps the model's
    with pytest.raises(ValueError, match="n_el_follower must be even"):
        Scenario(plant_mesh=(1, 1, 3))
