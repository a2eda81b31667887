# The shipped generalist (agents/pretrained/generalist.zip, docs/pretrained.md): behaviour
# cloning of the exact optimum (and of the failure-aware heuristic on failure episodes), then
# PPO on the training distribution (uavgbs_env.distribution: layouts, 100-800 stations, mission
# parameters around and between ds1 and ds2, failures on in half the instances).
# Budgeted in environment steps: 856 064 PPO steps = 209 rollouts of 128 envs x 32 steps (the
# shipped run, seed 2, stopped there on a 1800 s wall-time limit on 2 cores; this recipe stops
# at the same update count anywhere). The shipped model is that run's final checkpoint, trained
# with bc_epochs 100 and one learner thread; with 50 epochs and two threads (below) the recipe
# re-runs in 29 min 10 s on 2 idle cores (34 min with 100 epochs; 37 with one thread, the
# other core partly busy) and its
# final model scores 1.9734 on the selection key against the shipped 1.9766
# (benchmarks/results/selection.md). Two threads assume the second core is idle.
distribution: true
failure_share: 0.5
bc: optimum
bc_episodes: 4000
bc_epochs: 50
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
threads: 2
timesteps: 856064
seed: 2
out: runs/generalist
progress: false
