# Segmenter parameters (cue). Run:
#   ros2 run cue_ros segmenter --ros-args --params-file config/segmenter_cue.yaml
#   python -m cue_ros.segmenter --ros-args --params-file config/segmenter_cue.yaml
# Every parameter, its range and meaning: docs/segmenter.md. Unset ones keep their defaults.
# segmenter_cue.yaml and segmenter_cue_plus.yaml differ only in `method`.
/**:
  ros__parameters:
    # se | temp_scaling | cue | cue_plus | cue_plus_summed (shipped models); others need checkpoint
    method: cue
    domain: outdoor           # outdoor (LiDAR) | indoor (depth camera): picks the shipped model
    checkpoint: ""            # explicit checkpoint file; "" = the shipped model
    calibration: ""           # calibration JSON (bag_eval --fit-calibration); "" = checkpoint's
    device: cpu               # cpu | cuda
    voxel_size: 0.0           # metres; 0 = the checkpoint's
    max_points: 500000        # larger clouds are dropped (counted in /diagnostics)
    threads: 0                # torch intra-op threads; 0 = torch's default
    publish_rgb: true         # rgb field coloured by uncertainty, for RViz
    uncertainty_colormap_range: [0.004, 0.009]  # ~5-95 % of the shipped outdoor CUE / CUE+ variances (cards); se: [0.0, 1.0]
    uncertainty_threshold: 0.5
    input_qos_depth: 1        # keep-last-1 input: the node never builds a backlog
    input_qos_reliability: best_effort
    output_qos_depth: 2
    output_qos_reliability: reliable
