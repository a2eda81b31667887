# Single-instance training from scratch: one instance (contest dataset 1 by default), failures
# off, no stations-to-go columns (trained from scratch on one instance they cost length:
# docs/agents.md). Change the instance with --instance FILE --preset ds1|ds2.
instance: ../shared/data/contest2019_dataset1.csv
preset: ds1
init: none
failures: false
to_go_features: false
timesteps: 600000
seed: 0
out: runs/single
