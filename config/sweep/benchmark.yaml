# The benchmark of docs/results.md: every method of Step 4a on simulated indoor (depth camera)
# and outdoor (LiDAR) segmentation, and the CUE family on geometric features.
#   python -m cue_core.sweep run --config config/sweep/benchmark.yaml       # resumable
#   python -m cue_core.sweep table --config config/sweep/benchmark.yaml     # OUT/summary.md
# The full plan. The 2026-12-13 session ran part of it (docs/results.md gives the seeds of every
# row); `python -m cue_core.sweep run` continues where it stopped (finished jobs are skipped).
# Sized for a 2-core CPU (two single-thread jobs at once): outdoor 400 steps (~7 min),
# indoor 1500 steps (~8 min), head stages 200 steps. "_2stage" rows train only the variance
# heads (or the aux_error probe) on the frozen se network of the same seed, so they share its
# labels and mIoU; "_joint" rows train backbone and heads together (L = CE + lambda L_M).
out: runs/sweep
threads: 1
jobs: 2
n_boot: 0            # runs with several seeds: their spread over seeds is the interval
n_boot_single: 100   # runs with one seed: a 95 % scan bootstrap (cue_core.metrics.ScanResampledMetrics)
order: seed
# Every dataset pins the reflectivities and object counts it was generated with (manifest format 1,
# before the simulator's defaults became `distinct` and `small_objects: 2`; docs/simulator.md).
# and no colour image (format 3's depth camera has one; a nested dict replaces the whole camera,
# so the shifted camera of cue_core.sim.config.shifted_camera is spelled out).
datasets:
  outdoor: {domain: outdoor, kind: scans, seed: 0, n_train: 160, n_val: 60, n_test: 60,
            n_shifted: 60, scans_per_scene: 3,
            scene: {appearance: ambiguous, small_objects: 1.0}}
  indoor: {domain: indoor, kind: scans, seed: 0, n_train: 240, n_val: 60, n_test: 60,
           n_shifted: 60, scans_per_scene: 3, scene: {appearance: ambiguous, small_objects: 1.0},
           camera: {color: false},
           shifted_camera: &shifted_no_color {width: 212, height: 120, hfov_deg: 86.0,
                                              noise_scale: 3.0, dropout: 0.06, edge_dropout: 0.5,
                                              flying_pixels: 0.5, height_range: [0.9, 1.9],
                                              intensity_noise: 0.06, color: false}}
  indoor_small: {domain: indoor, kind: scans, seed: 0, n_train: 24, n_val: 60, n_test: 60,
                 n_shifted: 60, scans_per_scene: 3,
                 scene: {appearance: ambiguous, small_objects: 1.0},
                 camera: {color: false}, shifted_camera: *shifted_no_color}
  # feature pairs: the feature configs' sensors, more test pairs
  indoor_pairs: {domain: indoor, kind: pairs, seed: 0, n_train: 24, n_val: 6, n_test: 12,
                 n_shifted: 12, scans_per_scene: 4,
                 scene: {appearance: ambiguous, small_objects: 1.0},
                 camera: {width: 96, height: 72, color: false},
                 pairs: {fragment_views: 3, fragments_per_scene: 5},
                 shifted_camera: {width: 106, height: 60, hfov_deg: 86.0, noise_scale: 3.0,
                                  dropout: 0.06, edge_dropout: 0.5, flying_pixels: 0.5,
                                  height_range: [0.9, 1.9], color: false}}
  outdoor_pairs: {domain: outdoor, kind: pairs, seed: 0, n_train: 24, n_val: 6, n_test: 12,
                  n_shifted: 12, scans_per_scene: 4,
                  scene: {appearance: ambiguous, small_objects: 1.0}}
runs:
  # ---- segmentation: se (serves se, temp_scaling, rg) ----
  - name: outdoor_seg_se
    config: config/train/outdoor_segmentation_se.yaml
    dataset: outdoor
    seeds: [0, 1, 2, 3, 4]
    set: {optim.steps: 400, val_every: 100000}
    evaluate: [se, temp_scaling, rg]
  - name: indoor_seg_se
    config: config/train/indoor_segmentation_se.yaml
    dataset: indoor
    seeds: [0, 1, 2, 3, 4]
    set: {optim.steps: 1500, val_every: 100000}
    evaluate: [se, temp_scaling, rg]
  # ---- segmentation: CUE family, variance heads on the frozen se network ----
  - name: outdoor_seg_cue_plus_2stage
    config: config/train/outdoor_segmentation_cue_plus.yaml
    dataset: outdoor
    seeds: [0, 1, 2, 3, 4]
    init_from: outdoor_seg_se
    set: {method.two_stage: true, optim.steps: 0, optim.head_steps: 200, val_every: 100000}
  - name: outdoor_seg_cue_plus_summed_2stage
    config: config/train/outdoor_segmentation_cue_plus_summed.yaml
    dataset: outdoor
    seeds: [0, 1, 2, 3, 4]
    init_from: outdoor_seg_se
    set: {method.two_stage: true, optim.steps: 0, optim.head_steps: 200, val_every: 100000}
  - name: outdoor_seg_cue_2stage
    config: config/train/outdoor_segmentation_cue.yaml
    dataset: outdoor
    seeds: [0, 1, 2, 3, 4]
    init_from: outdoor_seg_se
    set: {method.two_stage: true, optim.steps: 0, optim.head_steps: 200, val_every: 100000}
  - name: indoor_seg_cue_plus_2stage
    config: config/train/indoor_segmentation_cue_plus.yaml
    dataset: indoor
    seeds: [0, 1, 2, 3, 4]
    init_from: indoor_seg_se
    set: {method.two_stage: true, optim.steps: 0, optim.head_steps: 200, val_every: 100000}
  - name: indoor_seg_cue_plus_summed_2stage
    config: config/train/indoor_segmentation_cue_plus_summed.yaml
    dataset: indoor
    seeds: [0, 1, 2, 3, 4]
    init_from: indoor_seg_se
    set: {method.two_stage: true, optim.steps: 0, optim.head_steps: 200, val_every: 100000}
  - name: indoor_seg_cue_2stage
    config: config/train/indoor_segmentation_cue.yaml
    dataset: indoor
    seeds: [0, 1, 2, 3, 4]
    init_from: indoor_seg_se
    set: {method.two_stage: true, optim.steps: 0, optim.head_steps: 200, val_every: 100000}
  # ---- geometric features: mu (FCGF hardest-contrastive) once, variance heads per method ----
  - name: indoor_feat_cue
    config: config/train/indoor_features_cue.yaml
    dataset: indoor_pairs
    seeds: [0]
    evaluate: [cue, rg]
  - name: indoor_feat_cue_plus_2stage
    config: config/train/indoor_features_cue_plus.yaml
    dataset: indoor_pairs
    seeds: [0]
    init_from: indoor_feat_cue
    set: {optim.steps: 0}
  - name: indoor_feat_cue_plus_summed_2stage
    config: config/train/indoor_features_cue_plus_summed.yaml
    dataset: indoor_pairs
    seeds: [0]
    init_from: indoor_feat_cue
    set: {optim.steps: 0}
  - name: outdoor_feat_cue
    config: config/train/outdoor_features_cue.yaml
    dataset: outdoor_pairs
    seeds: [0]
    evaluate: [cue, rg]
  - name: outdoor_feat_cue_plus_2stage
    config: config/train/outdoor_features_cue_plus.yaml
    dataset: outdoor_pairs
    seeds: [0]
    init_from: outdoor_feat_cue
    set: {optim.steps: 0}
  - name: outdoor_feat_cue_plus_summed_2stage
    config: config/train/outdoor_features_cue_plus_summed.yaml
    dataset: outdoor_pairs
    seeds: [0]
    init_from: outdoor_feat_cue
    set: {optim.steps: 0}
  # longer feature training (the 200-step networks above match 2-3 % of points: too weak)
  - name: indoor_feat_cue_long
    config: config/train/indoor_features_cue.yaml
    dataset: indoor_pairs
    seeds: [0]
    set: {optim.steps: 800, optim.gamma: 0.997, val_every: 400}
    evaluate: [cue, rg]
  - name: indoor_feat_cue_plus_long_2stage
    config: config/train/indoor_features_cue_plus.yaml
    dataset: indoor_pairs
    seeds: [0]
    init_from: indoor_feat_cue_long
    set: {optim.steps: 0}
  - name: indoor_feat_cue_plus_summed_long_2stage
    config: config/train/indoor_features_cue_plus_summed.yaml
    dataset: indoor_pairs
    seeds: [0]
    init_from: indoor_feat_cue_long
    set: {optim.steps: 0}
  - name: outdoor_feat_cue_long
    config: config/train/outdoor_features_cue.yaml
    dataset: outdoor_pairs
    seeds: [0]
    set: {optim.steps: 600, optim.gamma: 0.997, val_every: 300}
    evaluate: [cue, rg]
  - name: outdoor_feat_cue_plus_long_2stage
    config: config/train/outdoor_features_cue_plus.yaml
    dataset: outdoor_pairs
    seeds: [0]
    init_from: outdoor_feat_cue_long
    set: {optim.steps: 0}
  - name: outdoor_feat_cue_plus_summed_long_2stage
    config: config/train/outdoor_features_cue_plus_summed.yaml
    dataset: outdoor_pairs
    seeds: [0]
    init_from: outdoor_feat_cue_long
    set: {optim.steps: 0}
  # ---- segmentation: MC dropout, joint CUE training, the other baselines ----
  - name: outdoor_seg_mcd
    config: config/train/outdoor_segmentation_mcd.yaml
    dataset: outdoor
    seeds: [0, 1, 2]
    set: {optim.steps: 400, val_every: 100000, method.mc_passes: 16}
  - name: indoor_seg_mcd
    config: config/train/indoor_segmentation_mcd.yaml
    dataset: indoor
    seeds: [0, 1, 2]
    set: {optim.steps: 1500, val_every: 100000, method.mc_passes: 16}
  - name: outdoor_seg_cue_plus_joint
    config: config/train/outdoor_segmentation_cue_plus.yaml
    dataset: outdoor
    seeds: [0]
    set: {optim.steps: 400, val_every: 100000}
  - name: indoor_seg_cue_plus_joint
    config: config/train/indoor_segmentation_cue_plus.yaml
    dataset: indoor
    seeds: [0]
    set: {optim.steps: 1500, val_every: 100000}
  - name: outdoor_seg_aux_error
    config: config/train/outdoor_segmentation_aux_error.yaml
    dataset: outdoor
    seeds: [0]
    init_from: outdoor_seg_se
    set: {optim.steps: 0, optim.head_steps: 200, val_every: 100000}
  - name: indoor_seg_aux_error
    config: config/train/indoor_segmentation_aux_error.yaml
    dataset: indoor
    seeds: [0]
    init_from: indoor_seg_se
    set: {optim.steps: 0, optim.head_steps: 200, val_every: 100000}
  - name: outdoor_seg_au
    config: config/train/outdoor_segmentation_au.yaml
    dataset: outdoor
    seeds: [0]
    set: {optim.steps: 400, val_every: 100000}
  - name: indoor_seg_au
    config: config/train/indoor_segmentation_au.yaml
    dataset: indoor
    seeds: [0]
    set: {optim.steps: 1500, val_every: 100000}
  - name: outdoor_seg_dul
    config: config/train/outdoor_segmentation_dul.yaml
    dataset: outdoor
    seeds: [0]
    set: {optim.steps: 400, val_every: 100000}
  - name: outdoor_seg_rul
    config: config/train/outdoor_segmentation_rul.yaml
    dataset: outdoor
    seeds: [0]
    set: {optim.steps: 400, val_every: 100000}
  - name: indoor_seg_dul
    config: config/train/indoor_segmentation_dul.yaml
    dataset: indoor
    seeds: [0]
    set: {optim.steps: 1500, val_every: 100000}
  - name: indoor_seg_rul
    config: config/train/indoor_segmentation_rul.yaml
    dataset: indoor
    seeds: [0]
    set: {optim.steps: 1500, val_every: 100000}
  # ---- investigation (heads on the frozen se network unless "joint") ----
  - name: outdoor_seg_cue_plus_2stage_detach_cap
    config: config/train/outdoor_segmentation_cue_plus.yaml
    dataset: outdoor
    seeds: [0, 1, 2]
    init_from: outdoor_seg_se
    set: {method.two_stage: true, method.loss_variant: detach_pn, method.var_cap: 0.1,
          optim.steps: 0, optim.head_steps: 200, val_every: 100000}
  - name: indoor_seg_cue_plus_2stage_detach_cap
    config: config/train/indoor_segmentation_cue_plus.yaml
    dataset: indoor
    seeds: [0, 1, 2]
    init_from: indoor_seg_se
    set: {method.two_stage: true, method.loss_variant: detach_pn, method.var_cap: 0.1,
          optim.steps: 0, optim.head_steps: 200, val_every: 100000}
  - name: outdoor_seg_cue_plus_2stage_k3
    config: config/train/outdoor_segmentation_cue_plus.yaml
    dataset: outdoor
    seeds: [0]
    init_from: outdoor_seg_se
    set: {model.rank: 3, method.two_stage: true, optim.steps: 0, optim.head_steps: 200,
          val_every: 100000}
  - name: indoor_seg_cue_plus_2stage_k3
    config: config/train/indoor_segmentation_cue_plus.yaml
    dataset: indoor
    seeds: [0]
    init_from: indoor_seg_se
    set: {model.rank: 3, method.two_stage: true, optim.steps: 0, optim.head_steps: 200,
          val_every: 100000}
  - name: outdoor_seg_cue_plus_2stage_depth2
    config: config/train/outdoor_segmentation_cue_plus.yaml
    dataset: outdoor
    seeds: [0, 1, 2]
    init_from: outdoor_seg_se
    set: {model.var_head_depth: 2, method.two_stage: true, optim.steps: 0,
          optim.head_steps: 200, val_every: 100000}
  - name: indoor_seg_cue_plus_2stage_depth2
    config: config/train/indoor_segmentation_cue_plus.yaml
    dataset: indoor
    seeds: [0, 1, 2]
    init_from: indoor_seg_se
    set: {model.var_head_depth: 2, method.two_stage: true, optim.steps: 0,
          optim.head_steps: 200, val_every: 100000}
  - name: outdoor_seg_cue_2stage_all_anchors
    config: config/train/outdoor_segmentation_cue.yaml
    dataset: outdoor
    seeds: [0]
    init_from: outdoor_seg_se
    set: {method.ces_boundary_only: false, method.two_stage: true, optim.steps: 0,
          optim.head_steps: 200, val_every: 100000}
  - name: indoor_seg_cue_2stage_all_anchors
    config: config/train/indoor_segmentation_cue.yaml
    dataset: indoor
    seeds: [0]
    init_from: indoor_seg_se
    set: {method.ces_boundary_only: false, method.two_stage: true, optim.steps: 0,
          optim.head_steps: 200, val_every: 100000}
  - name: indoor_seg_cue_plus_joint_lambda0.1
    config: config/train/indoor_segmentation_cue_plus.yaml
    dataset: indoor
    seeds: [0]
    set: {method.metric_weight: 0.1, optim.steps: 1500, val_every: 100000}
  # ---- over-confident regime: long training on a small training set (24 scans, 125 epochs;
  # val / test / test_shifted are the indoor dataset's own scenes) ----
  - name: indoor_small_seg_se
    config: config/train/indoor_segmentation_se.yaml
    dataset: indoor_small
    seeds: [0]
    set: {optim.steps: 1500, val_every: 100000}
    evaluate: [se, temp_scaling]
  - name: indoor_small_seg_cue_plus_2stage
    config: config/train/indoor_segmentation_cue_plus.yaml
    dataset: indoor_small
    seeds: [0]
    init_from: indoor_small_seg_se
    set: {method.two_stage: true, optim.steps: 0, optim.head_steps: 200, val_every: 100000}
  - name: indoor_small_seg_cue_2stage
    config: config/train/indoor_segmentation_cue.yaml
    dataset: indoor_small
    seeds: [0]
    init_from: indoor_small_seg_se
    set: {method.two_stage: true, optim.steps: 0, optim.head_steps: 200, val_every: 100000}
  # ---- the shipped files themselves (cue_core/weights), evaluated only ----
  - {name: shipped_outdoor_se, checkpoint: cue_core/weights/outdoor_se.pt, dataset: outdoor,
     evaluate: [se, temp_scaling]}
  - {name: shipped_outdoor_cue, checkpoint: cue_core/weights/outdoor_cue.pt, dataset: outdoor}
  - {name: shipped_outdoor_cue_plus, checkpoint: cue_core/weights/outdoor_cue_plus.pt,
     dataset: outdoor}
  - {name: shipped_outdoor_cue_plus_summed, checkpoint: cue_core/weights/outdoor_cue_plus_summed.pt,
     dataset: outdoor}
  - {name: shipped_indoor_se, checkpoint: cue_core/weights/indoor_se.pt, dataset: indoor,
     evaluate: [se, temp_scaling]}
  - {name: shipped_indoor_cue, checkpoint: cue_core/weights/indoor_cue.pt, dataset: indoor}
  - {name: shipped_indoor_cue_plus, checkpoint: cue_core/weights/indoor_cue_plus.pt,
     dataset: indoor}
  - {name: shipped_indoor_cue_plus_summed, checkpoint: cue_core/weights/indoor_cue_plus_summed.pt,
     dataset: indoor}
