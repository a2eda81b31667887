# The shipped generalist (agents/pretrained/generalist.zip, docs/pretrained.md): behaviour
# cloning of the exact optimum (and of the failure-aware heuristic on failure episodes), then
# PPO on the training distribution (uavgbs_env.distribution: layouts, 100-800 stations, mission
# parameters around and between ds1 and ds2, failures on in half the instances).
# Budgeted in environment steps: 856 064 PPO steps = 209 rollouts of 128 envs x 32 steps (the
# shipped run, seed 2, stopped there on a 1800 s wall-time limit on 2 cores; this recipe stops
# at the same update count anywhere). Its final checkpoint is the shipped model.
distribution: true
failure_share: 0.5
bc: optimum
bc_episodes: 4000
bc_epochs: 100
bc_workers: 2
bc_failures: robust_length
bc_learning_rate: 0.0001
bc_replay: 16
eval_freq: 32768
eval_instances: 128
eval_failure_instances: 32
eval_failure_episodes: 16
length_weight: 3.0
# trained in the b order (closest to B: the default when run 27 trained; the default is relaxed now), decoded
# in the relaxed order as shipped (the model card's selection)
candidate_order: b
embed_dim: 64
attention_layers: 1
max_steps: 64
threads: 1
timesteps: 856064
seed: 2
out: runs/generalist
progress: false
