"""Third-party RL libraries drive the env unwrapped (the 'ecosystem' extra installs them):
TorchRL's spec checks with its info reader, its ActionMask over ``mask_in_observation``, its
GymWrapper over the native vector env, a Tianshou Collector, and the CleanRL-style PPO example."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import uavgbs_env  # noqa: F401  (registers UAVGBS-v1)
from uavgbs_env.vector_env import UAVGBSVectorEnv

ROOT = Path(__file__).resolve().parents[1]
KW = dict(instance="generated:40:1", max_candidates=8, full_info=False)


def test_torchrl_gym_env_specs_info_reader_and_action_mask():
    pytest.importorskip("torchrl")
    from torchrl.envs import GymEnv, TransformedEnv, check_env_specs
    from torchrl.envs.transforms import ActionMask

    env = GymEnv("UAVGBS-v1", mask_in_observation=True, **KW).auto_register_info_dict()
    check_env_specs(env)
    assert {"action_mask", "is_success", "reason_code", "length"} <= set(env.observation_spec.keys())
    masked = TransformedEnv(env, ActionMask(action_key="action", mask_key="action_mask"))
    td = masked.rollout(30, break_when_any_done=False)  # random actions within the mask: never invalid
    assert not (td["next", "reason_code"] == 8).any()


@pytest.mark.parametrize("mode", ["same_step", "disabled"])
def test_torchrl_gym_wrapper_over_the_native_vector_env(mode):
    pytest.importorskip("torchrl")
    from torchrl.envs import GymWrapper, check_env_specs

    env = GymWrapper(UAVGBSVectorEnv(4, autoreset_mode=mode, **KW))
    check_env_specs(env)
    assert env.batch_size == (4,)


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run)
def test_tianshou_collector_over_dummy_vector_env():
    pytest.importorskip("tianshou")
    from tianshou.algorithm.algorithm_base import RandomActionPolicy
    from tianshou.data import Batch, Collector, VectorReplayBuffer
    from tianshou.env import DummyVectorEnv

    class MaskedRandom(RandomActionPolicy):
        """A uniform valid node from the mask in the observation (integer actions)."""

        rng = np.random.default_rng(0)

        def forward(self, batch, state=None, **kwargs):
            masks = np.asarray(batch.obs.action_mask, dtype=bool)
            return Batch(act=np.array([self.rng.choice(np.flatnonzero(m)) if m.any() else 0 for m in masks]),
                         state=state)

    envs = DummyVectorEnv([lambda: gym.make("UAVGBS-v1", mask_in_observation=True, **KW) for _ in range(2)])
    policy = MaskedRandom(envs.action_space[0])
    buf = VectorReplayBuffer(400, len(envs))
    stats = Collector(policy, envs, buf).collect(n_step=200, reset_before_collect=True)
    assert stats.n_collected_steps >= 200 and len(buf) >= 200
    codes = buf.info["reason_code"][: len(buf)]
    assert np.isin(codes, [0, 1, 2, 4]).all() and (codes > 0).any()  # episodes ended, none on an invalid action


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run)
def test_cleanrl_style_ppo_example_runs():
    """examples/cleanrl_ppo.py: PPO over the native vector env with candidate-slot actions."""
    pytest.importorskip("torch")
    out = subprocess.run([sys.executable, str(ROOT / "examples" / "cleanrl_ppo.py"), "--total-steps", "2048",
                          "--num-envs", "16", "--instance", "generated:60:3"],
                         capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "success rate" in out.stdout
