# Simulator hardness (docs/simulator.md, "Hardness"): a plain softmax network (method se, the
# small backbone, the "10-minute" step counts) on datasets of the benchmark's sizes and seeds.
# The `*_v3` rows use the simulator's defaults (manifest format 3: per-class reflectivities
# `distinct` revision 2, `small_objects: 2`, the depth camera's colour image); the rows before
# them pin what they were drawn with (format 2: revision 1, `small_objects: 1`, no colour) and
# compare the `distinct` reflectivities with the benchmark's overlapping ones (`ambiguous`,
# config/sweep/benchmark.yaml; same seeds, so the same scenes and poses).
#   python -m cue_core.sweep run --config config/sweep/hardness.yaml [--only RUN ...]
#   python -m cue_core.sweep table --config config/sweep/hardness.yaml
out: runs/hardness
threads: 1
jobs: 1
n_boot: 0
order: seed
datasets:
  # manifest format 2 (the rows before small_objects and the colour image, pinned)
  outdoor_distinct: {domain: outdoor, kind: scans, seed: 0, n_train: 160, n_val: 60, n_test: 60,
                     n_shifted: 60, scans_per_scene: 3,
                     scene: {appearance: distinct, small_objects: 1.0, distinct_revision: 1}}
  indoor_distinct: {domain: indoor, kind: scans, seed: 0, n_train: 240, n_val: 60, n_test: 60,
                    n_shifted: 60, scans_per_scene: 3,
                    scene: {appearance: distinct, small_objects: 1.0, distinct_revision: 1},
                    camera: {color: false},
                    shifted_camera: {width: 212, height: 120, hfov_deg: 86.0, noise_scale: 3.0,
                                     dropout: 0.06, edge_dropout: 0.5, flying_pixels: 0.5,
                                     height_range: [0.9, 1.9], intensity_noise: 0.06,
                                     color: false}}
  # + the IR amplitude with the range falloff divided out by the camera (a calibrated image)
  indoor_distinct_rc: {domain: indoor, kind: scans, seed: 0, n_train: 240, n_val: 60, n_test: 60,
                       n_shifted: 60, scans_per_scene: 3,
                       scene: {appearance: distinct, small_objects: 1.0, distinct_revision: 1},
                       camera: {intensity_range_compensated: true, color: false},
                       shifted_camera: {width: 212, height: 120, hfov_deg: 86.0, noise_scale: 3.0,
                                        dropout: 0.06, edge_dropout: 0.5, flying_pixels: 0.5,
                                        height_range: [0.9, 1.9], intensity_noise: 0.06,
                                        intensity_range_compensated: true, color: false}}
  # manifest format 3 defaults: twice the objects of the rarest classes (scene.small_objects 2)
  outdoor_v3: {domain: outdoor, kind: scans, seed: 0, n_train: 160, n_val: 60, n_test: 60,
               n_shifted: 60, scans_per_scene: 3}
  indoor_v3: {domain: indoor, kind: scans, seed: 0, n_train: 240, n_val: 60, n_test: 60,
              n_shifted: 60, scans_per_scene: 3}
runs:
  - name: outdoor_distinct_seg_se
    config: config/train/outdoor_segmentation_se.yaml
    dataset: outdoor_distinct
    seeds: [0]
    set: {optim.steps: 400, val_every: 100000}
    evaluate: [se]
  - name: indoor_distinct_seg_se
    config: config/train/indoor_segmentation_se.yaml
    dataset: indoor_distinct
    seeds: [0]
    set: {optim.steps: 1500, val_every: 100000}
    evaluate: [se]
  # the issue's "10-minute run": about 10 min of one CPU thread here (with other jobs running)
  - name: outdoor_distinct_seg_se_10min
    config: config/train/outdoor_segmentation_se.yaml
    dataset: outdoor_distinct
    seeds: [0]
    set: {optim.steps: 570, val_every: 100000}
    evaluate: [se]
  - name: indoor_distinct_seg_se_10min
    config: config/train/indoor_segmentation_se.yaml
    dataset: indoor_distinct
    seeds: [0]
    set: {optim.steps: 2200, val_every: 100000}
    evaluate: [se]
  # does the CUE variance flag errors of a more accurate network? (heads on the frozen 10-min se)
  - name: outdoor_distinct_seg_cue_plus_2stage
    config: config/train/outdoor_segmentation_cue_plus.yaml
    dataset: outdoor_distinct
    seeds: [0]
    init_from: outdoor_distinct_seg_se_10min
    set: {method.two_stage: true, optim.steps: 0, optim.head_steps: 200, val_every: 100000}
  - name: indoor_distinct_seg_cue_plus_2stage
    config: config/train/indoor_segmentation_cue_plus.yaml
    dataset: indoor_distinct
    seeds: [0]
    init_from: indoor_distinct_seg_se_10min
    set: {method.two_stage: true, optim.steps: 0, optim.head_steps: 200, val_every: 100000}
  - name: indoor_distinct_rc_seg_se_10min
    config: config/train/indoor_segmentation_se.yaml
    dataset: indoor_distinct_rc
    seeds: [0]
    set: {optim.steps: 2200, val_every: 100000}
    evaluate: [se]
  # manifest format 3 defaults (small_objects 2), the same 10-minute run
  - name: outdoor_v3_seg_se_10min
    config: config/train/outdoor_segmentation_se.yaml
    dataset: outdoor_v3
    seeds: [0, 1]
    set: {optim.steps: 570, val_every: 100000}
    evaluate: [se]
  - name: indoor_v3_seg_se_10min
    config: config/train/indoor_segmentation_se.yaml
    dataset: indoor_v3
    seeds: [0]
    set: {optim.steps: 2200, val_every: 100000}
    evaluate: [se]
  # + the RGB-D camera's colour image as input (ones, IR amplitude, r, g, b)
  - name: indoor_v3_rgb_seg_se_10min
    config: config/train/indoor_segmentation_se.yaml
    dataset: indoor_v3
    seeds: [0, 1]
    set: {optim.steps: 2200, val_every: 100000, model.in_channels: 5,
          model.inputs: [intensity, rgb]}
    evaluate: [se]
