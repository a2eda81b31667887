"""The leaderboard (any policy, re-simulated, common random numbers), its backends and the Tune sweep."""

from __future__ import annotations

import json
import sys
import textwrap
from pathlib import Path

import pytest

from uavgbs.cli import main
from uavgbs.leaderboard import benchmark, evaluate_policy, write_outputs
from uavgbs.policies import Outcome, Runner, make_runner
from uavgbs_env.errors import UsageError

USER_POLICY = textwrap.dedent('''
    import numpy as np

    class NearestToB:
        """B when feasible, else the feasible node nearest to B: greedy, through the env's protocol."""

        def reset(self, instance):
            self.d_b = instance.dist[:, instance.dest]
            self.dest = instance.dest

        def act(self, obs, info):
            mask = info["action_mask"]
            if mask[self.dest]:
                return self.dest
            js = np.flatnonzero(mask)
            return int(js[np.argmin(self.d_b[js])])
''')


@pytest.fixture
def store(tmp_path):
    return tmp_path / "refs.sqlite"


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    d = tmp_path / "userpkg"
    d.mkdir()
    (d / "my_policies.py").write_text(USER_POLICY)
    monkeypatch.syspath_prepend(str(d))
    monkeypatch.setenv("PYTHONPATH", str(d))
    yield "my_policies:NearestToB"
    sys.modules.pop("my_policies", None)


def _comparable(board):
    """The leaderboard without what depends on the machine (timings) or the run (backend)."""
    def strip(x):
        if isinstance(x, dict):
            return {k: strip(v) for k, v in x.items() if "seconds" not in k}
        if isinstance(x, list):
            return [strip(v) for v in x]
        return x
    return strip({k: v for k, v in board.items() if k != "meta"})


def test_benchmark_cli_outputs(tmp_path, store, capsys):
    out = tmp_path / "lb"
    argv = ["benchmark", "--suite", "gen200-ds1", "--limit", "3", "--policies", "greedy,beam16",
            "--failures", "--episodes", "5", "--out", str(out), "--store", str(store), "--json"]
    assert main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["meta"]["references_computed"] == 3
    for f in ("leaderboard.md", "leaderboard.json", "per_instance.csv", "gap_distribution.png", "gap_vs_size.png",
              "time.png"):
        assert (out / f).stat().st_size > 0
    board = json.loads((out / "leaderboard.json").read_text())
    for name in ("greedy", "beam16"):
        p = board["policies"][name]
        assert {"instances", "reach_rate", "optimal_count_rate", "mean_count_gap", "mean_length_gap_pct",
                "mean_seconds", "success_rate", "mean_length"} <= set(p)
        assert p["instances"] == 3 and len(p["per_instance"]) == 3
        for r in p["per_instance"]:
            assert r["opt_count"] is not None and r["opt_length"] > 0
            if r["reached"]:
                assert r["count"] >= r["opt_count"]  # the optimum is certified: nobody beats it
                assert r["count_gap"] == r["count"] - r["opt_count"]
    assert board["policies"]["beam16"]["optimal_count_rate"] >= board["policies"]["greedy"]["optimal_count_rate"]
    md = (out / "leaderboard.md").read_text()
    assert "| beam16 | 3 |" in md and "success (5 ep.)" in md
    assert (out / "per_instance.csv").read_text().count("\n") == 1 + 2 * 3
    # a second run reuses the store
    assert main(argv) == 0
    assert json.loads(capsys.readouterr().out)["meta"]["references_computed"] == 0


def test_user_policy_from_module_path(tmp_path, store, user_module, capsys):
    """A user class given as module:Class is flown through the env's act(obs, info) protocol,
    under the same failure draws as the built-ins: it is greedy, so it scores as greedy."""
    board = benchmark("gen200-ds1", ["greedy", user_module], episodes=8, limit=3, store=store)
    g, u = (_comparable(board)["policies"][k] for k in ("greedy", user_module))
    for r in g["per_instance"] + u["per_instance"]:
        r.pop("policy"), r.pop("policy_reason")  # each says "dead end" its own way; the checker's reason is shared
    assert u == g
    # the Python API, with an object instead of a spec
    sys.path.insert(0, str(tmp_path / "userpkg"))
    import my_policies

    entry = evaluate_policy(my_policies.NearestToB(), "gen200-ds1", limit=3, store=store)
    assert entry["instances"] == 3 and entry["reach_rate"] == g["reach_rate"]
    # and on the command line
    assert main(["benchmark", "--suite", "gen200-ds1", "--limit", "2", "--policies", user_module,
                 "--out", str(tmp_path / "lb"), "--store", str(store)]) == 0
    assert f"| {user_module} | 2 |" in capsys.readouterr().out


def test_policy_file_path_and_errors(tmp_path, store):
    f = tmp_path / "pol.py"
    f.write_text(USER_POLICY)
    entry = evaluate_policy(f"{f}:NearestToB", "gen200-ds1", limit=1, store=store)
    assert entry["instances"] == 1
    with pytest.raises(UsageError, match="unknown built-in"):
        make_runner("greedyy")
    with pytest.raises(UsageError, match="no attribute"):
        make_runner(f"{f}:Missing")
    with pytest.raises(UsageError, match="cannot import"):
        make_runner("no_such_module_xyz:P")
    with pytest.raises(UsageError, match="no such model"):
        make_runner(f"agent:{tmp_path / 'none.zip'}")


def test_agent_pretrained_fails_in_one_line(tmp_path, capsys, monkeypatch):
    """A missing (or tampered) shipped model is one line, exit 2."""
    from agents import pretrained

    monkeypatch.setattr(pretrained, "MANIFEST", tmp_path / "no-manifest.json")
    rc = main(["benchmark", "--suite", "contest", "--policies", "greedy,agent:pretrained", "--out", str(tmp_path)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "agent:pretrained" in err


def test_lying_policy_is_caught_by_the_checker(store):
    class Liar(Runner):
        name = "liar"

        def fly(self, instance, u, episode=-1):  # claims a direct flight A -> B
            ids = instance.ids
            return Outcome(True, [int(ids[instance.start]), int(ids[instance.dest])], [], "", 0.0)

    entry = evaluate_policy(Liar(), "gen200-ds1", limit=2, store=store, episodes=3)
    assert entry["reach_rate"] == 0.0 and entry["success_rate"] == 0.0 and entry["resim_rejected"] == 2
    assert all(r["resim_rejected"] and r["count"] is None for r in entry["per_instance"])


@pytest.fixture(scope="module")
def ray_session():
    ray = pytest.importorskip("ray")
    yield ray
    if ray.is_initialized():
        ray.shutdown()


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run)
def test_ray_and_local_backends_identical(tmp_path, user_module, ray_session):
    specs = ["greedy", "beam16", "random", user_module]
    kw = dict(episodes=6, limit=3, seed=3)
    inline = benchmark("corridor200", specs, store=tmp_path / "a.sqlite", **kw)
    pool = benchmark("corridor200", specs, store=tmp_path / "b.sqlite", backend="local", workers=2, batch_size=1, **kw)
    ray = benchmark("corridor200", specs, store=tmp_path / "c.sqlite", backend="ray", workers=2, batch_size=1, **kw)
    assert ray["meta"]["backend"] == "ray" and ray["meta"]["references_computed"] == 3
    assert _comparable(inline) == _comparable(pool) == _comparable(ray)
    paths = write_outputs(ray, tmp_path / "lb")
    assert paths["md"].exists()


@pytest.mark.slow
def test_tune_sweep_end_to_end(tmp_path, ray_session, capsys):
    cfg = {"name": "tiny", "base": {"instance": "generated:200:0", "timesteps": 256, "n_envs": 2, "n_steps": 64,
                                    "batch_size": 64, "n_epochs": 1, "embed_dim": 8, "eval_freq": 128},
           "grid": {"seed": [0, 1]}, "max_concurrent": 2}
    path = tmp_path / "sweep.json"
    path.write_text(json.dumps(cfg))
    assert main(["sweep", "--config", str(path), "--out", str(tmp_path / "sw"), "--workers", "2"]) == 0
    out = capsys.readouterr().out
    assert "best checkpoint:" in out
    res = json.loads((tmp_path / "sw" / "sweep_results.json").read_text())
    assert len(res["trials"]) == 2 and {t["seed"] for t in res["trials"]} == {0, 1}
    for t in res["trials"]:
        assert not t["error"] and t["reports"] >= 2 and t["timesteps"] >= 256  # the periodic gap reached Tune
        assert Path(t["best_model"]).exists()
    assert Path(res["best_checkpoint"]).exists()


def test_sweep_config_errors(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"base": {"no_such_field": 1}}))
    from uavgbs.sweep import expand, load_config

    with pytest.raises(UsageError, match="unknown TrainConfig field"):
        expand(load_config(bad))
    y = tmp_path / "s.yaml"
    y.write_text("base:\n  timesteps: 10\ngrid:\n  seed: [0, 1]\n  learning_rate: [0.1, 0.2]\n")
    pytest.importorskip("yaml")
    assert len(expand(load_config(y))) == 4
