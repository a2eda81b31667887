"""The ``uavgbs`` command line: the JSON contract, readable output and one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys
from importlib.metadata import entry_points

import pytest

from uavgbs.cli import main
from uavgbs_env.loaders import resolve_instance
from uavgbs_env.route import simulate

KEYS = {"status", "count", "length", "route", "success_probability", "paper_probability", "seconds", "method"}


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_console_script_declared():
    assert any(ep.name == "uavgbs" and ep.value == "uavgbs.cli:main" for ep in entry_points(group="console_scripts"))


def test_solve_json_contract(capsys, data_dir):
    code, out, _ = run(capsys, "solve", "--instance", str(data_dir / "contest2019_dataset2.xlsx"), "--preset", "ds2",
                       "--json")
    d = json.loads(out)
    assert code == 0 and KEYS <= d.keys()
    assert d["status"] == "optimal" and d["count"] == 12 and d["method"] == "labels"
    assert d["length"] == pytest.approx(109342.28, abs=0.01)
    assert d["route"][0] == 0 and d["route"][-1] == 326


def test_solve_generated_default_readable(capsys):
    code, out, _ = run(capsys, "solve")
    assert code == 0 and "optimal" in out and "feasible;" in out and "v arr" in out
    inst = resolve_instance("generated")
    route = [int(x) for x in out.split("route: ")[1].splitlines()[0].split()]
    assert simulate(inst, route).feasible


def test_solve_options(capsys):
    code, out, _ = run(capsys, "solve", "--instance", "generated:150:2", "--set", "p=0.9", "--p-min", "0.9",
                       "--prob-model", "paper", "--order", "length-first", "--json")
    d = json.loads(out)
    assert code == 0 and d["p_min"] == 0.9 and d["prob_model"] == "paper" and d["order"] == "length-first"
    assert d["paper_probability"] >= 0.9 - 1e-12


def test_infeasible_exit_code(capsys):
    code, out, _ = run(capsys, "solve", "--instance", "generated:5:1", "--json")
    assert code == 1 and json.loads(out)["status"] == "infeasible" and json.loads(out)["route"] == []


def test_check(capsys, data_dir):
    f = str(data_dir / "contest2019_dataset1.csv")
    route = "0 503 294 91 607 540 250 340 277 612"
    code, out, _ = run(capsys, "check", "--instance", f, "--preset", "ds1", "--route", route)
    assert code == 0 and "feasible; 8 stations, 104861.06 m" in out
    assert "exact 0.64, paper 0.64" in out and "alone breaks the route: 91, 340" in out
    code, out, _ = run(capsys, "check", "--instance", f, "--preset", "ds1", "--route", route, "--fail", "503,91",
                       "--json")
    d = json.loads(out)
    assert code == 1 and not d["feasible"] and d["broken_at"] == 540 and d["success_probability"] == pytest.approx(0.64)


def test_generate(capsys, tmp_path):
    out_file = tmp_path / "g.json"
    code, out, _ = run(capsys, "generate", "--stations", "20", "--seed", "3", "--out", str(out_file), "--preset", "ds2")
    assert code == 0 and out_file.exists()
    code, out, _ = run(capsys, "solve", "--instance", str(out_file), "--json")  # JSON carries its parameters
    assert code in (0, 1) and json.loads(out)["status"] in ("optimal", "infeasible")


@pytest.mark.parametrize("argv,pattern", [
    (["solve", "--instance", "missing.csv", "--preset", "ds1"], "missing.csv: no such file"),
    (["solve", "--instance", "generated:abc"], "the station count N='abc' must be an integer"),
    (["solve", "--set", "alpha9=3"], "unknown parameter"),
    (["solve", "--set", "delta=-1"], "delta=-1.0 must be >= 0"),
    (["check", "--route", "0 12345 201"], "no node with id 12345"),
])
def test_user_errors_are_one_line(capsys, argv, pattern):
    code, out, err = run(capsys, *argv)
    assert code == 2 and pattern in err and "Traceback" not in err and err.count("\n") == 1


def test_bad_csv_via_subprocess(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("id,x,y,z,kind,problem\n0,0,0,0,A,0\n1,zz,0,0,V,0\n2,1,1,1,B,0\n")
    r = subprocess.run([sys.executable, "-m", "uavgbs.cli", "solve", "--instance", str(bad), "--preset", "ds1"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert r.stderr.strip() == f"uavgbs: error: {bad}: row 3, column 'x': 'zz' is not a number"


def test_usage_errors(capsys):
    with pytest.raises(SystemExit) as e:
        main(["solve", "--p-min", "2"])
    assert e.value.code == 2
    capsys.readouterr()
    assert main(["check", "--route", "0 x 3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "expected node ids" in err[0]


def test_plot(capsys, tmp_path):
    png = tmp_path / "route.png"
    code, out, _ = run(capsys, "solve", "--instance", "generated:120:4", "--plot", str(png))
    assert code == 0 and png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"
    route = out.split("route: ")[1].splitlines()[0]
    png2 = tmp_path / "check.png"
    code, _, _ = run(capsys, "check", "--instance", "generated:120:4", "--route", route, "--plot", str(png2))
    assert code == 0 and png2.exists()
