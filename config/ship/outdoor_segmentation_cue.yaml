# A shipped outdoor cue model: the train config with 600 steps.
# outdoor segmentation, method cue: simulated 32-beam LiDAR streets (SemanticKITTI-19 label set).
# Small sizes: a run takes a few minutes on a 2-core CPU. Only the method block (and the heads it
# needs) differs between the outdoor segmentation configs.
# python -m cue_core.train --config config/ship/outdoor_segmentation_cue.yaml \
#     --out runs/ship/outdoor_segmentation_cue
data:
  generate: true
  sim:
    domain: outdoor
    kind: scans
    seed: 0
    n_train: 24
    n_val: 6
    n_test: 6
    n_shifted: 6
    scans_per_scene: 3
    scene: {appearance: ambiguous, small_objects: 1.0}  # the reflectivities these models were trained on
  max_points: 0
model:
  task: segmentation
  backbone: small
  in_channels: 2
  num_classes: 19
  embed_dim: 96
  heads: cue
  voxel_size: 0.1
method:
  name: cue
  metric_weight: 1.0
  kl_weight: 1.0e-4
optim:
  steps: 600
  head_steps: 0
  batch_size: 2
  lr: 0.05
  momentum: 0.9
  weight_decay: 1.0e-4
  schedule: cosine
  warmup_steps: 30
augment:
  enabled: true
  rotation_deg: 360.0
  scale_min: 0.8
  scale_max: 1.2
seed: 0
val_every: 300
log_every: 10
checkpoint_every: 100
threads: 0
