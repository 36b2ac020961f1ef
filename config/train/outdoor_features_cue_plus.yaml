# outdoor geometric features (KITTI-like LiDAR scan pairs a few metres apart), method cue_plus.
# mu is trained first with FCGF's hardest-contrastive loss (SGD, exponential decay); for the CUE
# family it is then frozen while the variance heads train with L_M on CEM triplets
# (module FEAT, prior variance 1/32, KL weight 1e-6). 0.3 m voxels, tau1 = 0.45 m (FCGF KITTI).
# Small sizes: a few minutes on a 2-core CPU.
# python -m cue_core.train --config config/train/outdoor_features_cue_plus.yaml \
#     --out runs/outdoor_features_cue_plus
data:
  generate: true
  sim:
    domain: outdoor
    kind: pairs
    seed: 0
    n_train: 24
    n_val: 6
    n_test: 12
    n_shifted: 12
    scans_per_scene: 4
  max_points: 12000
model:
  task: features
  backbone: small
  in_channels: 1
  embed_dim: 32
  heads: cue_plus
  voxel_size: 0.3
  rank: 1
method:
  name: cue_plus
  kl_weight: 1.0e-6
  var_prior: 0.03125
optim:
  steps: 200
  head_steps: 100
  batch_size: 2
  lr: 0.1
  momentum: 0.8
  weight_decay: 1.0e-4
  schedule: exponential
  gamma: 0.99
  head_optimizer: adam
  head_lr: 1.0e-3
augment:
  enabled: true
  rotation_deg: 360.0
  scale_min: 0.8
  scale_max: 1.2
contrastive:
  positive_radius: 0.45
  negative_radius: 0.9
  num_positives: 1024
  num_candidates: 256
cem:
  radius: 0.45
  num_pos: 1024
  symmetric: true
seed: 0
val_every: 100
log_every: 10
checkpoint_every: 100
threads: 0
