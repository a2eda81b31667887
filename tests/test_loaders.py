"""Loaders, writers and parameter validation: every bad input gets a clear error."""

from __future__ import annotations

import numpy as np
import openpyxl
import pytest

from uavgbs_env.generator import generate
from uavgbs_env.instance import InstanceError
from uavgbs_env.loaders import load_instance, resolve_instance, save_instance
from uavgbs_env.params import ParameterError, Params, get_preset, parse_overrides

GOOD = """id,x,y,z,kind,problem
0,0,50000,5000,A,0
1,1000,50000,5000,V,1
2,2000,50000,5000,H,0
3,3000,50000,5000,B,0
"""


def write(tmp_path, text, name="inst.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_good_csv(tmp_path):
    inst = load_instance(write(tmp_path, GOOD), preset="ds1")
    assert inst.n == 4 and inst.ids.tolist() == [0, 1, 2, 3]
    assert inst.kinds.tolist() == ["A", "V", "H", "B"] and inst.problem.tolist() == [False, True, False, False]
    assert inst.dist[0, 3] == pytest.approx(3000.0)


@pytest.mark.parametrize("text,pattern", [
    ("", r"inst.csv: the file is empty"),
    ("id,x,y,z,kind,problem\n", r"inst.csv: no data rows"),
    (GOOD.replace(",problem", ""), r"row 1 \(header\): missing column\(s\) problem"),
    (GOOD.replace(",problem", ",problem,colour"), r"unexpected column\(s\) 'colour'"),
    (GOOD.replace("1,1000,", "1,abc,"), r"row 3, column 'x': 'abc' is not a number"),
    (GOOD.replace("1,1000,", "1,nan,"), r"row 3, column 'x': 'nan' is not a finite number"),
    (GOOD.replace("2,2000,50000", "2,2000,"), r"row 4, column 'y': empty cell"),
    (GOOD.replace("2,2000", "1,2000"), r"row 4, column 'id': duplicate id 1 \(first at row 3\)"),
    (GOOD.replace("0,0,50000,5000,A", "0,0,50000,5000,H"), r"expected exactly one A node, found none"),
    (GOOD.replace("2,2000,50000,5000,H", "2,2000,50000,5000,B"), r"exactly one B node, found 2, at row 4, row 5"),
    (GOOD.replace(",H,0", ",X,0"), r"row 4, column 'kind': unknown kind 'X'"),
    (GOOD.replace("A,0", "A,1"), r"row 2, column 'problem': A cannot be a problem station"),
    (GOOD.replace("V,1", "V,2"), r"row 3, column 'problem': problem flag '2' must be 0 or 1"),
    (GOOD + "4,1,2\n", r"row 6: 3 cells, the header has 6"),
    (GOOD.replace("1,1000", "1.5,1000"), r"row 3, column 'id': '1.5' is not an integer"),
])
def test_bad_csv(tmp_path, text, pattern):
    with pytest.raises(InstanceError, match=pattern):
        load_instance(write(tmp_path, text), preset="ds1")


def test_missing_file_and_type(tmp_path):
    with pytest.raises(InstanceError, match="no such file"):
        load_instance(tmp_path / "nope.csv", preset="ds1")
    with pytest.raises(InstanceError, match="unknown file type '.dat'"):
        load_instance(write(tmp_path, GOOD, "x.dat"), preset="ds1")
    with pytest.raises(InstanceError, match="no parameters given"):
        load_instance(write(tmp_path, GOOD))
    with pytest.raises(InstanceError, match="is a directory"):
        load_instance(tmp_path, preset="ds1")


def _workbook(tmp_path, rows, note=True, name="w.xlsx", sheets=("data1",)):
    wb = openpyxl.Workbook()
    ws = wb.active
    ws.title = sheets[0]
    if note:
        ws.append(["note"])
        ws.append(["编号", "X", "Y", "Z", "校正点类型", "第三问点标记"])
    for r in rows:
        ws.append(list(r))
    for extra in sheets[1:]:
        wb.create_sheet(extra).append(["nothing here"])
    p = tmp_path / name
    wb.save(p)
    return p


XROWS = [(0, 0, 50000, 5000, "A点", 0), (1, 1000, 50000, 5000, 1, 1), (2, 2000, 50000, 5000, 0, 0),
         (3, 3000, 50000, 5000, "B点", 0)]


def test_good_xlsx(tmp_path):
    inst = load_instance(_workbook(tmp_path, XROWS), preset="ds2")
    assert inst.kinds.tolist() == ["A", "V", "H", "B"] and inst.problem.tolist() == [False, True, False, False]
    assert inst.params == get_preset("ds2")


def test_bad_xlsx(tmp_path):
    with pytest.raises(InstanceError, match=r"no data sheet"):
        load_instance(_workbook(tmp_path, [], sheets=("notes", "more")), preset="ds1")
    rows = [list(r) for r in XROWS]
    rows[2] = rows[2] + [None, "oops"]
    with pytest.raises(InstanceError, match=r"sheet 'data1' row 5, column H: unexpected extra value 'oops'"):
        load_instance(_workbook(tmp_path, rows), preset="ds1")
    rows = [list(r) for r in XROWS]
    rows[1][2] = None
    with pytest.raises(InstanceError, match=r"sheet 'data1' row 4, column C \(y\): missing value"):
        load_instance(_workbook(tmp_path, rows), preset="ds1")
    rows = [list(r) for r in XROWS]
    rows[1][3] = "high"
    with pytest.raises(InstanceError, match=r"row 4, column 'z': 'high' is not a number"):
        load_instance(_workbook(tmp_path, rows), preset="ds1")
    bad = tmp_path / "fake.xlsx"
    bad.write_text("not a zip")
    with pytest.raises(InstanceError, match="cannot open as an .xlsx workbook"):
        load_instance(bad, preset="ds1")


def test_contest_xlsx_equals_csv(data_dir):
    for k, preset in ((1, "ds1"), (2, "ds2")):
        a = load_instance(data_dir / f"contest2019_dataset{k}.xlsx", preset=preset)
        b = load_instance(data_dir / f"contest2019_dataset{k}.csv", preset=preset)
        assert a.ids.tolist() == b.ids.tolist()
        np.testing.assert_allclose(a.xyz, b.xyz, rtol=0, atol=1e-9)
        assert a.kinds.tolist() == b.kinds.tolist() and a.problem.tolist() == b.problem.tolist()
        assert a.ids[a.start] == 0 and a.ids[a.dest] == a.ids.max()
    assert (a.n, b.n) == (327, 327)


def test_round_trip(tmp_path):
    inst = generate(30, seed=3, params=get_preset("ds2"))
    for name in ("g.csv", "g.json"):
        save_instance(inst, tmp_path / name)
        back = load_instance(tmp_path / name, preset="ds2")
        assert back.ids.tolist() == inst.ids.tolist() and back.kinds.tolist() == inst.kinds.tolist()
        np.testing.assert_array_equal(back.xyz, inst.xyz)  # repr() round-trips floats exactly
        assert back.problem.tolist() == inst.problem.tolist() and back.params == inst.params
    assert load_instance(tmp_path / "g.json").params == get_preset("ds2")  # JSON keeps its parameters
    with pytest.raises(InstanceError, match="cannot write '.txt'"):
        save_instance(inst, tmp_path / "g.txt")


def test_bad_json(tmp_path):
    with pytest.raises(InstanceError, match=r"not valid JSON \(line 1"):
        load_instance(write(tmp_path, "{oops", "j.json"))
    with pytest.raises(InstanceError, match="has no 'params'"):
        load_instance(write(tmp_path, '{"nodes": []}', "j.json"))
    with pytest.raises(InstanceError, match=r"nodes\[0\]: missing key\(s\) z, kind, problem"):
        load_instance(write(tmp_path, '{"nodes": [{"id": 0, "x": 0, "y": 0}]}', "j.json"), preset="ds1")
    with pytest.raises(InstanceError, match=r"'params': parameter p=1.5 must be in \[0, 1\]"):
        load_instance(write(tmp_path, '{"params": {"alpha1": 1, "alpha2": 1, "beta1": 1, "beta2": 1, "theta": 1,'
                                       ' "delta": 0.001, "p": 1.5, "cap": 5}, "nodes": []}', "j.json"))


@pytest.mark.parametrize("change,pattern", [
    (dict(delta=-0.001), r"delta=-0.001 must be >= 0"),
    (dict(p=1.2), r"p=1.2 must be in \[0, 1\]"),
    (dict(p=-0.1), r"p=-0.1 must be in \[0, 1\]"),
    (dict(alpha1=0), r"alpha1=0.0 must be > 0"),
    (dict(theta=-3), r"theta=-3.0 must be > 0"),
    (dict(cap=-1), r"cap=-1.0 must be >= 0"),
    (dict(beta2=float("nan")), r"beta2=nan is not finite"),
    (dict(alpha2="x"), r"alpha2='x' is not a number"),
])
def test_bad_params(change, pattern):
    base = get_preset("ds1").to_dict()
    base.update(change)
    with pytest.raises(ParameterError, match=pattern):
        Params(**base)


def test_overrides():
    p = get_preset("ds1").with_overrides(parse_overrides(["alpha1=20", "p=0.9"]))
    assert (p.alpha1, p.p, p.alpha2) == (20.0, 0.9, 15.0)
    with pytest.raises(ParameterError, match="unknown parameter"):
        get_preset("ds1").with_overrides({"alpha9": 1})
    with pytest.raises(ParameterError, match="expected NAME=VALUE"):
        parse_overrides(["alpha1"])
    with pytest.raises(ParameterError, match="'abc' is not a number"):
        parse_overrides(["p=abc"])
    with pytest.raises(ParameterError, match="unknown preset 'ds3'"):
        get_preset("ds3")


def test_resolve_generated():
    a = resolve_instance("generated:40:7", preset="ds2", overrides={"p": 0.9})
    assert a.n_stations == 40 and a.params.p == 0.9 and a.params.alpha1 == 20
    assert resolve_instance(None).n_stations == 200
    with pytest.raises(InstanceError, match="station count N=.x. must be an integer"):
        resolve_instance("generated:x")
