# The raw track (issue 30, item 3): the shipped generalist's recipe (recipes/generalist.yaml,
# same budget, seed and behaviour cloning) with to_go_features off, so the observation has no
# stations-to-go (relaxation) columns: what learning does on geometry, errors and limits alone.
# Not shipped; measure it as the featured model is: benchmarks/bench_generalist.py --model runs/raw.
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
embed_dim: 64
attention_layers: 1
max_steps: 64
threads: 1
timesteps: 856064
seed: 2
to_go_features: false
out: runs/raw
progress: false
