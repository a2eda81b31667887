"""Figures and the env's render modes: shapes, content that can be checked, files written."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.image as mpimg  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from uavgbs_env.env import UAVGBSEnv  # noqa: E402
from uavgbs_env.generator import generate  # noqa: E402
from uavgbs_env.render import (  # noqa: E402
    plot_error_profile,
    plot_route,
    plot_route_3d,
    plot_stations,
    profile_points,
    save_route_figure,
)
from uavgbs_env.route import simulate  # noqa: E402

DS1_ROUTE = [0, 503, 294, 91, 607, 540, 250, 340, 277, 612]


def test_profile_points_are_the_saw_tooth(ds1):
    trace = simulate(ds1, DS1_ROUTE, failed=[294])
    d, v, h = profile_points(trace)
    assert len(d) == 1 + 2 * len(trace.legs) and d[0] == v[0] == h[0] == 0.0
    delta = ds1.params.delta
    for k, leg in enumerate(trace.legs):
        # each leg rises by delta * its length from the previous corrected value
        assert v[2 * k + 1] - v[2 * k] == pytest.approx(delta * leg.leg)
        assert h[2 * k + 1] - h[2 * k] == pytest.approx(delta * leg.leg)
        assert d[2 * k + 1] == d[2 * k + 2] == pytest.approx(leg.distance)
    # the failed H correction at 294 leaves h at min(h, cap) = 5 instead of 0
    k294 = [r.node_id for r in trace.legs].index(294)
    assert h[2 * k294 + 2] == pytest.approx(ds1.params.cap)


def test_axes_functions_draw(ds1):
    fig = plt.figure(figsize=(10, 4))
    ax1 = fig.add_subplot(1, 3, 1)
    plot_stations(ax1, ds1)
    line = plot_route(ax1, ds1, DS1_ROUTE, failed=[294])
    np.testing.assert_allclose(line.get_xdata(), ds1.xyz[ds1.indices_of(DS1_ROUTE), 0] / 1000)
    assert ax1.get_xlabel() == "x (km)" and ax1.get_legend() is not None
    ax2 = fig.add_subplot(1, 3, 2)
    plot_error_profile(ax2, simulate(ds1, DS1_ROUTE, failed=[91]))  # breaks at 540
    assert "distance" in ax2.get_xlabel() and ax2.get_legend() is not None
    labels = [t.get_text() for t in ax2.get_legend().get_texts()]
    assert any("failed" in t for t in labels) and any("broken" in t for t in labels)
    ax3 = fig.add_subplot(1, 3, 3, projection="3d")
    line3 = plot_route_3d(ax3, ds1, DS1_ROUTE)
    assert len(line3.get_data_3d()[2]) == len(DS1_ROUTE)
    plt.close(fig)


def test_save_route_figure(tmp_path, ds1):
    path = tmp_path / "route.png"
    save_route_figure(ds1, DS1_ROUTE, path, failed=[294], title="ds1")
    img = mpimg.imread(path)
    assert img.shape[0] > 600 and img.shape[1] > 1500 and img.shape[2] in (3, 4)
    assert img[..., :3].std() > 0.05  # not a blank canvas


@pytest.mark.parametrize("observation", ["full", "compact"])
def test_env_render_modes(observation):
    inst = generate(150, seed=1)
    env = UAVGBSEnv(inst, render_mode="rgb_array", observation=observation)
    env.reset(seed=0)
    first = env.render()
    assert first.shape == (480, 1200, 3) and first.dtype == np.uint8
    rng = np.random.default_rng(0)
    for _ in range(3):
        env.step(int(rng.choice(np.flatnonzero(env.action_masks()))))
    frame = env.render()
    assert frame.shape == first.shape and (frame != first).any()  # the route was drawn
    env.close()

    env = UAVGBSEnv(inst, render_mode="ansi")
    env.reset(seed=0)
    text0 = env.render()
    assert isinstance(text0, str) and "v = 0.000" in text0
    a = int(np.flatnonzero(env.action_masks())[0])
    env.step(a)
    text = env.render()
    assert f"at node {inst.ids[a]}" in text and "feasible next nodes" in text and str(inst.ids[a]) in text

    env = UAVGBSEnv(inst, render_mode="human")  # Agg backend: draws without a window
    env.reset(seed=0)
    env.step(a)
    env.close()
    with pytest.raises(ValueError, match="render_mode"):
        UAVGBSEnv(inst, render_mode="video")


def test_no_render_mode_warns_and_returns_none():
    env = UAVGBSEnv(generate(100, seed=1))
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.render() is None


@pytest.mark.parametrize("mode", ["rgb_array", "ansi"])
def test_check_env_render(mode):
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    # made through gym.make so the checker also re-makes it in the other render modes
    env = gym.make("UAVGBS-v0", instance=generate(60, seed=2), render_mode=mode, invalid_action="terminate",
                   observation="compact").unwrapped
    check_env(env)
    env.close()



def test_import_chooses_no_backend_and_files_need_no_pyplot(tmp_path):
    # a fresh interpreter: importing the module and writing a figure file leave pyplot unimported
    import subprocess
    import sys

    path = tmp_path / "r.png"
    code = "\n".join([
        "import sys",
        "import uavgbs_env.render as r",
        "assert 'matplotlib.pyplot' not in sys.modules, 'the import pulled in pyplot'",
        "from uavgbs_env.generator import generate",
        "inst = generate(seed=0)",
        "route = [int(inst.ids[inst.start]), int(inst.ids[inst.dest])]",
        f"r.save_route_figure(inst, route, {str(path)!r}, dpi=40)",
        "assert 'matplotlib.pyplot' not in sys.modules, 'a figure file pulled in pyplot'",
    ])
    subprocess.run([sys.executable, "-c", code], check=True)
    assert path.stat().st_size > 0
