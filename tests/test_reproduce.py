"""`uavgbs reproduce` end to end on the contest data, checked against independent solves."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from baselines.labels import solve
from uavgbs.cli import main
from uavgbs.reproduce.paper_reference import PUBLISHED, TABLE3_LEVELS, published
from uavgbs.reproduce.run import reconstruct_route
from uavgbs_env.probability import exact_probability, paper_probability
from uavgbs_env.route import simulate

ROOT = Path(__file__).resolve().parents[1]
PAPER_TEXT = ROOT.parent / "shared" / "reference" / "000_b5e0c4880ddfb49f.txt"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _md_table(md: str, first_header: str) -> list[list[str]]:
    """The rows of the markdown table whose header starts with ``| first_header |``."""
    lines = md.splitlines()
    start = next(k for k, ln in enumerate(lines) if ln.startswith(f"| {first_header} |"))
    rows = []
    for ln in lines[start + 2:]:
        if not ln.startswith("|"):
            break
        rows.append([c.strip() for c in ln.strip().strip("|").split("|")])
    return rows


def _run(tmp: Path, data_dir: Path, *extra: str) -> dict:
    code = main(["reproduce", "--data", str(data_dir), "--out", str(tmp), "--mc-samples", "5000", "--quiet",
                 "--no-adaptive", *extra])
    assert code == 0
    for name in ("report.md", "report.json"):
        assert (tmp / name).stat().st_size > 0
    return json.loads((tmp / "report.json").read_text())


def _check_table(report: dict, md: str, instance, name: str) -> None:
    rows = report["datasets"][name]["table"]
    settings = [(None, "deterministic")] + [(q, m) for q in TABLE3_LEVELS for m in ("paper", "exact")]
    assert [(r["p_min"], r["model"]) for r in rows] == settings
    md_rows = [r for r in _md_table(md, "case") if r[1] == name]
    assert len(md_rows) == len(rows)
    for (q, model), row, mdr in zip(settings, rows, md_rows):
        # independent solve with the label solver
        plan = solve(instance, p_min=q, prob_model="exact" if model == "deterministic" else model)
        ours = row["ours"]
        assert plan.status == ours["status"] == "optimal"
        assert ours["count"] == plan.count and ours["length"] == pytest.approx(plan.length, abs=1e-6)
        # the route is the checker's: feasible, same length, both probabilities recomputed here
        trace = simulate(instance, ours["route"])
        assert trace.feasible and trace.length == pytest.approx(ours["length"], abs=1e-6)
        assert ours["p_exact"] == pytest.approx(exact_probability(instance, ours["route"]), abs=1e-12)
        assert ours["p_paper"] == pytest.approx(paper_probability(instance, ours["route"]), abs=1e-12)
        if q is not None:
            p = ours["p_exact"] if model == "exact" else ours["p_paper"]
            assert p >= q - 1e-12
            assert row["meets_exact"] == (ours["p_exact"] >= q - 1e-12)
        mc = row["check"]["monte_carlo"]
        assert mc["low"] <= ours["p_exact"] <= mc["high"]
        # the published columns are the paper's data, the difference is ours - theirs
        pub = published(int(name[-1]), q)
        if pub is not None and pub.count is not None:
            assert row["published"]["count"] == pub.count and row["published"]["length"] == pub.length
            assert row["diff"]["count"] == plan.count - pub.count
            assert row["diff"]["length"] == pytest.approx(plan.length - pub.length, abs=1e-6)
            assert row["explanation"]
            assert mdr[4] == str(pub.count) and mdr[5] == f"{pub.length:.2f}"
            assert mdr[8] == f"{plan.count - pub.count:+d}" and mdr[9] == f"{plan.length - pub.length:+.2f}"
        else:
            assert mdr[4] == "-" and row["diff"] is None
        # the markdown shows the JSON's values
        assert mdr[2] == ("none" if q is None else f"{q:g}") and mdr[3] == model
        assert mdr[6] == str(plan.count) and mdr[7] == f"{plan.length:.2f}"
        assert float(mdr[10]) == pytest.approx(ours["p_exact"], rel=1e-5)
        assert float(mdr[11]) == pytest.approx(ours["p_paper"], rel=1e-5)
    for f in report["datasets"][name]["figures"]:
        assert f["file"] in md


def _check_curve(report: dict, instance, name: str) -> None:
    """Each step of the trade-off curve is the optimum inside its interval (independent solves
    at the interval's midpoint), and consecutive steps differ."""
    for model, curve in report["datasets"][name]["curves"].items():
        steps = curve["steps"]
        assert curve["status"] == "complete" and steps and steps[-1]["hi"] == pytest.approx(1.0)
        for a, b in zip(steps, steps[1:]):
            assert a["hi"] == pytest.approx(b["lo"]) and (a["count"], a["length"]) != (b["count"], b["length"])
        for s in steps:
            mid = (s["lo"] + s["hi"]) / 2 if s["hi"] > s["lo"] else s["hi"]
            plan = solve(instance, p_min=mid, prob_model=model)
            assert plan.count == s["count"] and plan.length == pytest.approx(s["length"], abs=1e-6)


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run)
def test_reproduce_ds2_with_milp(tmp_path, data_dir, ds2):
    report = _run(tmp_path, data_dir, "--datasets", "2", "--milp-time-limit", "5", "--floor", "0.4")
    md = (tmp_path / "report.md").read_text()
    _check_table(report, md, ds2, "ds2")
    _check_curve(report, ds2, "ds2")
    rows = report["datasets"]["ds2"]["table"]
    for r in rows:
        if r["model"] == "exact":
            assert r["milp"] is None
            continue
        m = r["milp"]
        assert m is not None and m["verdict"] in ("confirmed", "unproven"), m
        assert m["time_limit"] == 5
        if m["verdict"] == "confirmed":
            assert m["status"] == "optimal" and m["count"] == r["ours"]["count"]
            assert m["length"] == pytest.approx(r["ours"]["length"], rel=1e-6)
        else:  # an unproven MILP result is reported as such, with its status
            assert m["status"] in ("time_limit", "feasible") and m["status"] in md
    # the deterministic MILP is quick on ds2: it must confirm the label optimum
    assert rows[0]["milp"]["verdict"] == "confirmed"
    # figures are real PNGs
    pngs = [f["file"] for f in report["datasets"]["ds2"]["figures"]] + [f["file"] for f in report["figures"]]
    assert {"ds2_p0.8_map.png", "ds2_p1_profiles.png", "ds2_tradeoff.png", "model_gap.png"} <= set(pngs)
    for f in pngs:
        assert (tmp_path / f).read_bytes()[:8] == PNG_MAGIC
    # the paper-model optimum at 0.64 is one whose true probability falls short (the models' gap)
    r64 = next(r for r in rows if r["p_min"] == 0.64 and r["model"] == "paper")
    assert r64["meets_exact"] == (r64["ours"]["p_exact"] >= 0.64 - 1e-12)
    gap_md = _md_table(md, "data | CPS")
    assert len(gap_md) == sum(1 for g in report["model_gap"] if g["p_paper"] - g["p_exact"] > 1e-9)


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run)
def test_reproduce_ds1_no_milp(tmp_path, data_dir, ds1):
    report = _run(tmp_path, data_dir, "--datasets", "1", "--no-milp")
    md = (tmp_path / "report.md").read_text()
    _check_table(report, md, ds1, "ds1")
    assert all(r["milp"] is None for r in report["datasets"]["ds1"]["table"])
    assert "skipped (--no-milp)" in md
    # the paper's two listed routes: their orders recovered and re-checked independently
    routes = {e["p_min"]: e for e in report["datasets"]["ds1"]["published_routes"] if e["by"] == "seed paper"}
    for q in (1.0, 0.8):
        e, pub = routes[q], published(1, q)
        orders = reconstruct_route(ds1, pub.stations)
        assert e["route"] == orders[0]["route"]
        trace = simulate(ds1, e["route"])
        assert trace.feasible and sorted(e["route"][1:-1]) == sorted(pub.stations)
        assert abs(trace.length - pub.length) < 1.0  # the paper prints metres
    assert routes[0.8]["check"]["breaking"] == [294] and routes[0.8]["breaking_matches"] is True


def test_reconstruct_route_is_every_feasible_order(ds2):
    # the contest route's stations in any order: the checker-accepted orders, shortest first
    route = [0, 163, 114, 8, 309, 305, 123, 45, 160, 92, 93, 61, 292, 326]
    stations = route[1:-1][:6]
    orders = reconstruct_route(ds2, stations[::-1])
    lengths = [o["length"] for o in orders]
    assert lengths == sorted(lengths)
    import itertools

    feasible = []
    for perm in itertools.permutations(stations):
        t = simulate(ds2, [0, *perm, 326])
        if t.feasible:
            feasible.append(t.length)
    assert lengths == pytest.approx(sorted(feasible))


@pytest.mark.skipif(not PAPER_TEXT.exists(), reason="seed paper text not beside the checkout")
def test_published_values_are_quoted_from_the_paper():
    text = " ".join(PAPER_TEXT.read_text().split())
    for r in PUBLISHED:
        if r.by != "seed paper" or r.count is None:
            continue
        assert " ".join(r.quote.split()) in text, r.quote[:60]
        assert f"{int(r.length):,}" in r.quote
        assert r.source.startswith("Section 4")
        for s in r.stations:
            assert re.search(rf"\b{s}\b", text)


def test_reproduce_bad_input(tmp_path, capsys):
    assert main(["reproduce", "--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "nowhere" in err and "not a folder" in err
    with pytest.raises(SystemExit) as exc:
        main(["reproduce", "--datasets", "3"])
    assert exc.value.code == 2
    assert main(["reproduce", "--data", str(tmp_path), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "contest2019_dataset1.csv" in capsys.readouterr().err


def test_adaptive_section_is_guarded(monkeypatch, ds2):
    import uavgbs.reproduce.run as rep

    try:
        import baselines.adaptive as adaptive
    except Exception:  # noqa: BLE001 - not there: the section says so instead of failing
        out = rep.adaptive_section(ds2, [12], 1.0)
        assert out["available"] is False and out["error"]
        return

    def boom(*a, **k):
        raise RuntimeError("adaptive exploded")

    monkeypatch.setattr(adaptive, "adaptive_vs_fixed_table", boom)
    out = rep.adaptive_section(ds2, [12], 1.0)
    assert out["available"] is True and "adaptive exploded" in out["error"]
    from uavgbs.reproduce.markdown import adaptive_md

    md = adaptive_md([{"budget": 12, "x": 0.5}])
    assert "budget" in md[0] and "0.5" in md[0]
