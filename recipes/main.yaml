# The main job: `python train.py` (no arguments) runs this recipe. It fine-tunes the shipped
# generalist on one generated 200-station instance where half the stations are problem
# stations, so correction failures matter (its optimum has 9 stations but succeeds with
# probability 0.41; the shortest route with P = 1 has 11), with failures sampled in training.
# About 4 minutes on 2 cores. Every key is an agents.config.TrainConfig field (docs/training.md).
instance: generated:200:4:problem-0.5
failures: true
init: pretrained
# the shipped generalist's network (init loads its weights into this shape)
embed_dim: 64
attention_layers: 1
timesteps: 200000
seed: 0
out: runs/agent
