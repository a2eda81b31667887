"""Issue 11: honest exit codes, no traceback on a bad path or a corrupt file, one reading of
parameters, no code run from a model file. One test (at least) per defect class; the CLI
is run in a subprocess where the exit code matters."""

from __future__ import annotations

import base64
import csv
import importlib.util
import io
import json
import math
import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from zips import rewrite_zip

from uavgbs_env.errors import EXIT_INFEASIBLE, EXIT_LIMIT, EXIT_USAGE, ModelError, OutputPathError
from uavgbs_env.generator import GeneratorConfig, generate
from uavgbs_env.instance import InstanceError
from uavgbs_env.loaders import load_instance, read_csv, read_json, resolve_instance, save_instance
from uavgbs_env.params import get_preset

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def cli(*argv, timeout=300):
    r = subprocess.run([sys.executable, "-m", "uavgbs.cli", *map(str, argv)], capture_output=True, text=True,
                       env=ENV, timeout=timeout, cwd=str(ROOT))
    return r.returncode, r.stdout, r.stderr


def one_line_error(err: str, *needles: str) -> None:
    lines = [x for x in err.strip().splitlines() if not x.startswith("uavgbs: --adaptive: time limit")]
    assert len(lines) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in lines[0], (n, lines[0])


def _train_py():
    spec = importlib.util.spec_from_file_location("train_script", ROOT / "train.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def small(n=40, box_km=50, seed=0):
    return generate(config=GeneratorConfig(n_stations=n, box=(box_km * 1e3, box_km * 1e3, box_km * 1e2)), seed=seed)


def strict_loads(text: str):
    def bad(c):
        raise AssertionError(f"non-standard JSON constant {c}")
    return json.loads(text, parse_constant=bad)


# -- 1. exit codes, one --time-limit check ------------------------------------------------------------
def test_time_limit_without_route_exits_3(data_dir):
    code, out, _ = cli("solve", "--instance", data_dir / "contest2019_dataset1.csv", "--preset", "ds1",
                       "--p-min", "0.8", "--time-limit", "0.01")
    assert code == EXIT_LIMIT and "time_limit" in out and "no route" in out


def test_infeasible_exits_1_and_answer_exits_0(tmp_path):
    code, out, _ = cli("solve", "--instance", "generated:30:1", "--set", "alpha1=0.001", "--set", "beta2=0.001",
                       "--json")
    assert code == EXIT_INFEASIBLE and strict_loads(out)["status"] == "infeasible"
    assert cli("solve")[0] == 0  # the generated default has a route


@pytest.mark.parametrize("value", ["0", "-1", "nan", "inf"])
@pytest.mark.parametrize("method", ["labels", "milp"])
def test_time_limit_checked_once_for_labels_and_milp(capsys, value, method):
    from uavgbs.cli import main

    assert main(["solve", "--instance", "generated:20:1", "--method", method, "--time-limit", value]) == EXIT_USAGE
    one_line_error(capsys.readouterr().err, "--time-limit", "finite number of seconds > 0")


def test_check_time_limit_library():
    from baselines.labels import solve
    from baselines.plan import check_time_limit

    for bad in (0, -1, math.nan, math.inf, True):
        with pytest.raises(ValueError, match="time_limit"):
            check_time_limit(bad)
        with pytest.raises(ValueError, match="time_limit"):
            solve(small(10), time_limit=bad)
    assert check_time_limit(None) is None and check_time_limit(2) == 2.0


# -- 3. one resolution rule -----------------------------------------------------------------------------
def test_json_keeps_its_parameters_everywhere(tmp_path):
    import gymnasium as gym

    import uavgbs_env  # noqa: F401  (registers UAVGBS-v0)

    path = tmp_path / "my.json"
    assert cli("generate", "--stations", "200", "--out", path, "--preset", "ds2")[0] == 0
    env = gym.make("UAVGBS-v0", instance=str(path)).unwrapped
    assert env.instance.params == get_preset("ds2") == resolve_instance(str(path)).params
    env2 = gym.make("UAVGBS-v0", instance=str(path), preset="ds1").unwrapped
    assert env2.instance.params == get_preset("ds1")
    assert gym.make("UAVGBS-v0").unwrapped.instance.params == get_preset("ds1")  # generated default keeps ds1


def test_csv_without_preset_is_an_error_everywhere(tmp_path):
    from uavgbs_env.env import UAVGBSEnv

    path = tmp_path / "x.csv"
    save_instance(small(10), path)
    with pytest.raises(InstanceError, match="preset"):
        UAVGBSEnv(str(path))
    code, _, err = cli("solve", "--instance", path)
    assert code == 2
    one_line_error(err, "preset")
    assert UAVGBSEnv(str(path), preset="ds2").instance.params == get_preset("ds2")


# -- 4. output paths --------------------------------------------------------------------------------------
@pytest.mark.slow  # run by `pytest -m slow` (.ci/run)
def test_output_paths_one_line_before_work(tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("x")
    cases = [
        (["generate", "--stations", "5", "--out", tmp_path], "is a folder"),
        (["generate", "--stations", "5", "--out", afile / "x.json"], "it is a file"),
        (["solve", "--instance", "generated:20:1", "--plot", afile / "p.png"], "it is a file"),
        (["solve", "--instance", "generated:20:1", "--plot", tmp_path], "is a folder"),
        (["solve", "--instance", "generated:20:1", "--method", "milp", "--export", tmp_path], "is a folder"),
        (["check", "--instance", "generated:20:1", "--route", "0 21", "--plot", afile / "sub" / "p.png"],
         "it is a file"),
        (["evaluate", "--instance", "generated:10:1", "--episodes", "0", "--out", afile], "is a file"),
        (["reproduce", "--out", afile], "is a file"),
    ]
    for argv, reason in cases:
        code, out, err = cli(*argv)
        assert code == EXIT_USAGE, (argv, err)
        one_line_error(err, reason)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]  # nothing half-written
    rc = _train_py().main(["--out", str(afile), "--timesteps", "10", "--no-progress"])
    assert rc == EXIT_USAGE


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root ignores permissions")
def test_read_only_folder(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        code, _, err = cli("generate", "--stations", "5", "--out", ro / "x.json")
        assert code == EXIT_USAGE
        one_line_error(err, "not writable")
    finally:
        ro.chmod(0o700)


def test_read_only_checks_unit(tmp_path, monkeypatch):
    from uavgbs_env import paths

    monkeypatch.setattr(paths.os, "access", lambda *a, **k: False)
    with pytest.raises(OutputPathError, match="not writable"):
        paths.check_output_file(tmp_path / "x.json", "--out")
    with pytest.raises(OutputPathError, match="not writable"):
        paths.check_output_dir(tmp_path, "--out")


def test_plot_reports_the_file_really_written(tmp_path):
    target = tmp_path / "fig"
    code, out, _ = cli("solve", "--plot", target)
    assert code == 0 and (tmp_path / "fig.png").exists() and not target.exists()
    assert f"figure written to {target}.png" in out


def test_atomic_write_leaves_nothing_on_error(tmp_path):
    from uavgbs_env.paths import atomic_write

    target = tmp_path / "f.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_write(target) as fh:
            fh.write("half")
            raise RuntimeError("interrupted")
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["f.txt"]


# -- 5. corrupt input ---------------------------------------------------------------------------------------
CSV_HEAD = "id,x,y,z,kind,problem\n"


def test_huge_ids(tmp_path):
    p = tmp_path / "big.csv"
    p.write_text(CSV_HEAD + f"0,0,0,0,A,0\n{2**63},1,1,1,V,0\n2,5,5,5,B,0\n")
    with pytest.raises(InstanceError, match=r"row 3, column 'id'.*out of range"):
        read_csv(p, get_preset("ds1"))
    j = tmp_path / "big.json"
    nodes = [{"id": 0, "x": 0, "y": 0, "z": 0, "kind": "A", "problem": 0},
             {"id": 2**64, "x": 1, "y": 1, "z": 1, "kind": "V", "problem": 0},
             {"id": 2, "x": 5, "y": 5, "z": 5, "kind": "B", "problem": 0}]
    j.write_text(json.dumps({"params": get_preset("ds1").to_dict(), "nodes": nodes}))
    with pytest.raises(InstanceError, match=r"nodes\[1\], column 'id'.*out of range"):
        read_json(j)
    p.write_text(CSV_HEAD + f"0,0,0,0,A,0\n{2**63 - 1},1,1,1,V,0\n2,5,5,5,B,0\n")  # the largest int64 is fine
    assert read_csv(p, get_preset("ds1")).ids[1] == 2**63 - 1


def test_truncated_xlsx(tmp_path):
    openpyxl = pytest.importorskip("openpyxl")
    wb = openpyxl.Workbook()
    ws = wb.active
    ws.append(["note"])
    ws.append(["id", "X", "Y", "Z", "kind", "problem"])
    for row in ([0, 0, 0, 0, "A点", 0], [1, 10, 10, 10, 1, 0], [2, 20, 20, 20, "B点", 0]):
        ws.append(row)
    good = tmp_path / "good.xlsx"
    wb.save(good)
    bad = tmp_path / "bad.xlsx"
    rewrite_zip(good, bad, lambda n, d: d[: len(d) // 2] if n.startswith("xl/worksheets/sheet") else d)
    with pytest.raises(InstanceError, match="bad.xlsx.*corrupt or truncated"):
        load_instance(bad, preset="ds1")


def test_deep_json_and_unknown_params(tmp_path):
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(InstanceError, match="deep.json"):
        load_instance(deep)
    doc = json.loads(_json_text(small(5)))
    doc["params"]["alpha9"] = 1
    p = tmp_path / "params.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(InstanceError, match=r"params.json: 'params': unknown key\(s\) 'alpha9'") as e:
        load_instance(p)
    assert "__init__" not in str(e.value)


def _json_text(inst) -> str:
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "i.json"
        save_instance(inst, path)
        return path.read_text()


def test_generated_too_large_is_a_clear_error():
    """generated:20000 loads (nothing dense is built at load any more: issue 16); asking for
    the dense distance matrix is the clear error with its memory estimate, not a NumPy one."""
    inst = resolve_instance("generated:20000")
    assert inst.n == 20002
    with pytest.raises(InstanceError, match=r"20002 nodes need .* GiB"):
        inst.dist  # noqa: B018 - the property is the O(n^2) allocation


def test_distance_matrix_blocks_match_the_direct_formula():
    from uavgbs_env.instance import distance_matrix

    xyz = np.random.default_rng(0).uniform(0, 1e5, size=(300, 3))
    diff = xyz[:, None, :] - xyz[None, :, :]
    assert np.array_equal(distance_matrix(xyz), np.sqrt(np.einsum("ijk,ijk->ij", diff, diff)))


def test_generate_feasible_too_few_stations_and_train_stations_0(capsys):
    code, _, err = cli("generate", "--feasible", "--stations", "3", "--out", "/tmp/never-written.json")
    assert code == EXIT_USAGE and not Path("/tmp/never-written.json").exists()
    one_line_error(err, "no instance with a feasible route")
    with pytest.raises(SystemExit) as e:
        _train_py().main(["--set", "instance=null", "--generator", "--set", "generator_stations=0", "--no-progress"])
    assert e.value.code == 2 and "generator_stations = 0" in capsys.readouterr().err


# -- 6. no hang on an unreachable P = 1 ----------------------------------------------------------------------
def test_adaptive_p1_unreachable_is_proven_at_once(tmp_path):
    inst = generate(30, seed=1)
    allp = type(inst)(inst.ids, inst.xyz, inst.kinds, inst.is_station.copy(), inst.params, inst.name)
    path = tmp_path / "allp.json"
    save_instance(allp, path)
    code, out, err = cli("solve", "--instance", path, "--adaptive", "--p-min", "1", "--set", "cap=1000", timeout=120)
    assert code == EXIT_INFEASIBLE and "infeasible" in out
    assert "time limit 600 s (default" in err
    code, out, _ = cli("solve", "--instance", path, "--adaptive", "--p-min", "1", "--set", "cap=1000", "--json")
    assert code == EXIT_INFEASIBLE and strict_loads(out)["status"] == "infeasible"


def test_adaptive_refuses_max_stations():
    code, _, err = cli("solve", "--adaptive", "--p-min", "0.5", "--max-stations", "3")
    assert code == EXIT_USAGE
    one_line_error(err, "--max-stations")


# -- 7. the Gymnasium contract ------------------------------------------------------------------------------
def test_check_env_passes_with_the_defaults():
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    import uavgbs_env  # noqa: F401

    env = gym.make("UAVGBS-v0").unwrapped
    assert env.invalid_action == "terminate"
    check_env(env)
    env.reset(seed=0)
    bad = int(np.flatnonzero(~env.action_masks())[1])
    _, r, term, _, info = env.step(bad)
    assert term and info["reason"] == "invalid_action" and r == -env.failure_penalty


def test_env_rejects_bad_actions_flags_and_options():
    from uavgbs_env.env import UAVGBSEnv

    env = UAVGBSEnv("generated:20:1")
    env.reset(seed=0)
    for a in (1.5, True, np.float64(1.0), "1", np.array([1.0])):
        with pytest.raises(ValueError, match="not a node index"):
            env.step(a)
    assert env.route_ids == [0]
    j = int(np.flatnonzero(env.action_masks())[0])
    env.step(np.int64(j))  # NumPy integers (action_space.sample()) are fine
    with pytest.raises(ValueError, match="failures='no'"):
        UAVGBSEnv("generated:20:1", failures="no")
    with pytest.raises(ValueError, match="unknown option"):
        env.reset(options={"start": 3})
    env.reset(options={})  # empty options are fine


def test_absurd_coordinates_rejected_with_the_row(tmp_path):
    p = tmp_path / "far.csv"
    p.write_text(CSV_HEAD + "0,0,0,0,A,0\n1,1e45,1,1,V,0\n2,5,5,5,B,0\n")
    with pytest.raises(InstanceError, match=r"far.csv: row 3, column 'x'.*1e\+15"):
        read_csv(p, get_preset("ds1"))
    with pytest.raises(InstanceError, match="magnitude"):
        type(small(3))(np.arange(3), [[0, 0, 0], [1e16, 0, 0], [1, 1, 1]], ["A", "V", "B"], [0, 0, 0],
                       get_preset("ds1"))


# -- 8. strict JSON -------------------------------------------------------------------------------------------
def test_check_json_is_strict_on_an_unreachable_leg():
    code, out, _ = cli("check", "--instance", "generated:20:1", "--set", "delta=1e305", "--route", "0 21", "--json")
    assert code == EXIT_INFEASIBLE
    d = strict_loads(out)
    leg = d["legs"][0]
    assert leg["v_arrival"] is None and "v_arrival" in leg["non_finite"] and leg["note"]


# -- 9. messages ------------------------------------------------------------------------------------------------
def test_messages_name_the_option(capsys):
    from uavgbs.cli import main

    assert main(["check", "--instance", "generated:20:1", "--route", "0 21", "--fail", "abc"]) == 2
    one_line_error(capsys.readouterr().err, "--fail 'abc'")
    assert main(["generate", "--stations", "5", "--seed", "-1", "--out", "/tmp/x.json"]) == 2
    one_line_error(capsys.readouterr().err, "--seed -1", "seed")
    assert main(["solve", "--instance", "generated:10:-1"]) == 2
    one_line_error(capsys.readouterr().err, "the seed -1")


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run)
def test_evaluate_without_a_route(tmp_path):
    inst = resolve_instance("generated:60:1", overrides={"theta": 0.001})  # stations reachable, B never
    path = tmp_path / "noroute.json"
    save_instance(inst, path)
    code, out, err = cli("evaluate", "--instance", path, "--episodes", "0", "--out", tmp_path / "rep")
    assert code == EXIT_INFEASIBLE, err
    assert "no route exists" in out and "nan" not in out and "None stations" not in out


# -- 2 and 10. training runs: resume, and model files that are code ------------------------------------------
@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    from agents.config import TrainConfig
    from agents.training import train

    base = tmp_path_factory.mktemp("rel")
    inst_path = base / "small.json"
    save_instance(small(), inst_path)
    out = base / "run"
    logs = []
    train(TrainConfig(instance=str(inst_path), timesteps=300, n_envs=2, n_steps=128, batch_size=128, n_epochs=1,
                      eval_freq=256, out=str(out), progress=False), log=logs.append)
    assert any("stops at 512 steps" in m for m in logs)  # --timesteps 300 runs whole rollouts: said so
    return out


def test_resume_refuses_identity_options_and_applies_budget_ones(run_dir, tmp_path, capsys):
    out = tmp_path / "r"
    shutil.copytree(run_dir, out)
    tp = _train_py()
    for argv, flag in ((["--set", "embed_dim=32"], "--set embed_dim"), (["--instance", "generated:30:1"], "--instance"),
                       (["--preset", "ds2"], "--preset"), (["--set", "n_steps=64"], "--set n_steps")):
        rc = tp.main(["--out", str(out), "--resume", "--no-progress", "--set", "report_episodes=-1", *argv])
        assert rc == EXIT_USAGE
        one_line_error(capsys.readouterr().err.replace("train.py: error:", "uavgbs: error:"), flag, "state.json")
    progress1 = (out / "logs" / "run-1" / "progress.csv").read_text()
    # an interrupted run wrote a row after its last checkpoint: it is dropped, not duplicated
    state = json.loads((out / "state.json").read_text())
    with open(out / "eval.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    stale = dict(rows[-1], timesteps=str(state["timesteps"] + 128), tag="stale")
    with open(out / "eval.csv", "a", newline="") as fh:
        csv.DictWriter(fh, fieldnames=list(rows[0])).writerow(stale)
    (out / "state.json").write_text(json.dumps({k: v for k, v in state.items() if k != "runs"}))  # interrupted
    rc = tp.main(["--out", str(out), "--resume", "--no-progress", "--set", "report_episodes=-1",
                  "--timesteps", str(state["timesteps"] + 256), "--lr", "0.0005"])
    assert rc == 0
    new = json.loads((out / "state.json").read_text())
    assert new["timesteps"] >= state["timesteps"] + 256
    assert new["config"]["learning_rate"] == 0.0005
    assert any(c["option"] == "--lr" and c["to"] == 0.0005 for c in new["resume_changes"])
    assert (out / "logs" / "run-1" / "progress.csv").read_text() == progress1  # not overwritten
    assert (out / "logs" / "run-2" / "progress.csv").exists()
    with open(out / "eval.csv", newline="") as fh:
        after = list(csv.DictReader(fh))
    steps = [(int(r["timesteps"]), r["tag"]) for r in after]
    assert len(steps) == len(set(steps)) and "stale" not in {t for _, t in steps}
    assert [r for r in after[: len(rows)]] == rows  # the old rows are kept as they were


def test_resume_corrupt_state_and_checkpoint(run_dir, tmp_path, capsys):
    tp = _train_py()
    out = tmp_path / "s"
    shutil.copytree(run_dir, out)
    (out / "state.json").write_text("{broken")
    assert tp.main(["--out", str(out), "--resume", "--no-progress"]) == EXIT_USAGE
    assert "state.json" in capsys.readouterr().err
    out2 = tmp_path / "c"
    shutil.copytree(run_dir, out2)
    data = (out2 / "checkpoint.zip").read_bytes()
    (out2 / "checkpoint.zip").write_bytes(data[: len(data) // 2])
    assert tp.main(["--out", str(out2), "--resume", "--no-progress"]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert "checkpoint.zip" in err and "Traceback" not in err


class _Payload:
    """Unpickling this creates a file: what a crafted model zip would do."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (open, (self.path, "w"))


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run)
def test_model_file_is_never_unpickled(run_dir, tmp_path):
    import agents

    marker = tmp_path / "pwned"
    payload = base64.b64encode(pickle.dumps(_Payload(str(marker)))).decode()

    def poison(name, data):
        if name == "data":
            d = json.loads(data)
            d["lr_schedule"] = {":type:": "<class 'function'>", ":serialized:": payload}
            d["observation_space"] = {":type:": "<class 'x'>", ":serialized:": payload}
            return json.dumps(d).encode()
        return data

    evil = tmp_path / "evil.zip"
    rewrite_zip(run_dir / "best_model.zip", evil, poison)
    agent = agents.load(evil)  # rebuilt from uavgbs.json + weights: the payload is never read
    assert agent.max_candidates == 16 and not marker.exists()
    bare = tmp_path / "bare.zip"  # a plain SB3 zip (no uavgbs.json): refused, not unpickled
    rewrite_zip(evil, bare, lambda n, d: None if n == "uavgbs.json" else d)
    with pytest.raises(ModelError, match="bare.zip: not a uavgbs model"):
        agents.load(bare)
    code, _, err = cli("evaluate", "--model", bare, "--instance", "generated:10:1", "--episodes", "0",
                       "--out", tmp_path / "rep")
    assert code == EXIT_USAGE and not marker.exists()
    one_line_error(err, "bare.zip")
    # a pickled object inside policy.pth is refused by weights_only, never run
    buf = io.BytesIO()
    import torch as th

    th.save({"w": _Payload(str(marker))}, buf)
    pth = tmp_path / "pth.zip"
    rewrite_zip(run_dir / "best_model.zip", pth, lambda n, d: buf.getvalue() if n == "policy.pth" else d)
    with pytest.raises(ModelError, match="policy.pth is corrupt or not plain tensors"):
        agents.load(pth)
    assert not marker.exists()


def test_corrupt_model_zips(run_dir, tmp_path):
    import agents

    data = (run_dir / "best_model.zip").read_bytes()
    trunc = tmp_path / "trunc.zip"
    trunc.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(ModelError, match="trunc.zip"):
        agents.load(trunc)
    garbage = tmp_path / "garbage.zip"
    rewrite_zip(run_dir / "best_model.zip", garbage, lambda n, d: d[: len(d) // 2] if n == "policy.pth" else d)
    with pytest.raises(ModelError, match="garbage.zip: policy.pth"):
        agents.load(garbage)
    meta = tmp_path / "meta.zip"
    rewrite_zip(run_dir / "best_model.zip", meta, lambda n, d: b"{" if n == "uavgbs.json" else d)
    with pytest.raises(ModelError, match="meta.zip: uavgbs.json is not valid JSON"):
        agents.load(meta)

    def older_features(name, d):  # a model saved before the stations-to-go features existed
        if name != "uavgbs.json":
            return d
        m = json.loads(d)
        box = m["observation_space"]["spaces"]["candidate_features"]
        box["shape"][-1] = 21
        for key in ("low", "high"):
            if isinstance(box[key], list):
                box[key] = [row[:21] for row in box[key]]
        return json.dumps(m).encode()

    old = tmp_path / "old.zip"
    rewrite_zip(run_dir / "best_model.zip", old, older_features)
    with pytest.raises(ModelError, match=r"old.zip: the model reads 21 candidate features .* retrain"):
        agents.load(old)


# -- property: malformed rows give a valid instance or an InstanceError naming the row/file -----------------------
_cell = st.one_of(st.text(max_size=6), st.integers(-2**70, 2**70).map(str), st.floats(allow_nan=True).map(repr),
                  st.sampled_from(["A", "B", "V", "H", "0", "1", "", " ", "1e400", "-0", "nan", "inf", "1.5"]))
_row = st.lists(_cell, min_size=4, max_size=8)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(rows=st.lists(_row, min_size=0, max_size=6))
def test_property_malformed_csv(tmp_path, rows):
    p = tmp_path / "p.csv"
    lines = ["0,0,0,0,A,0", "99,10,10,10,B,0"]
    with open(p, "w", newline="", encoding="utf-8") as fh:
        fh.write(CSV_HEAD + "\n".join(lines) + "\n")
        w = csv.writer(fh)
        for r in rows:
            w.writerow(r)
    try:
        inst = read_csv(p, get_preset("ds1"))
    except InstanceError as exc:
        assert str(p) in str(exc) and ("row" in str(exc) or "column" in str(exc) or "file" in str(exc)), str(exc)
    else:
        assert inst.n == 2 + sum(1 for r in rows if any(c.strip() for c in r))


_value = st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70), st.floats(allow_nan=True),
                   st.text(max_size=5), st.lists(st.integers(), max_size=2), st.dictionaries(st.text(max_size=2),
                                                                                           st.integers(), max_size=2))
_node = st.dictionaries(st.sampled_from(["id", "x", "y", "z", "kind", "problem", "extra"]), _value, max_size=7)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(nodes=st.lists(st.one_of(_node, _value), max_size=5), params=st.one_of(st.none(), _value, _node))
def test_property_malformed_json(tmp_path, nodes, params):
    p = tmp_path / "p.json"
    doc = {"nodes": [{"id": 0, "x": 0, "y": 0, "z": 0, "kind": "A", "problem": 0}, *nodes,
                     {"id": 99, "x": 10, "y": 10, "z": 10, "kind": "B", "problem": 0}],
           "params": get_preset("ds1").to_dict() if params is None else params}
    p.write_text(json.dumps(doc))
    try:
        inst = read_json(p)
    except InstanceError as exc:
        assert str(p) in str(exc), str(exc)
    else:
        assert inst.n == len(doc["nodes"])
