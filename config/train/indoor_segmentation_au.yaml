# indoor segmentation, method au: simulated depth-camera rooms (ScanNet-20 label set);
# input x, y, z + the camera's IR amplitude (in_channels 2).
# Small sizes: a run takes a few minutes on a 2-core CPU. Only the method block (and the heads it
# needs) differs between the indoor segmentation configs.
# python -m cue_core.train --config config/train/indoor_segmentation_au.yaml \
#     --out runs/indoor_segmentation_au
data:
  generate: true
  sim:
    domain: indoor
    kind: scans
    seed: 0
    n_train: 36
    n_val: 9
    n_test: 9
    n_shifted: 9
    scans_per_scene: 3
  max_points: 0
model:
  task: segmentation
  backbone: small
  in_channels: 2
  num_classes: 20
  embed_dim: 96
  heads: au
  voxel_size: 0.05
method:
  name: au
optim:
  steps: 300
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
val_every: 100
log_every: 10
checkpoint_every: 100
threads: 0
