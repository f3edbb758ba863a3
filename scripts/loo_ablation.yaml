# The paper's Table III (its SPVSoAP3D ablation rows and baselines), leave-one-out over the four
# small simulated sequences of `python scripts/loo_ablation.py data`, at a 2-core CPU budget:
# every learned row gets the same small training (cr 0.16 backbones, 4096 points, in-batch hard
# mining, 2 epochs of at most 192 tuples, lr 5e-4): about a minute of training per model and fold
# (a fold of all eight rows, testing included, took 25-30 min on 2 cores) instead of the paper's
# 50 epochs on a GPU. Rows are as the paper names them, plus two with the default model's fixed
# row-frame features (README, "The default model"): with the paper's FC, and without it as the
# default model has it.
models:
  "SPVSoAP3D (stages 1-2)": &spv
    model: spvsoap3d
    model_config: {cr: 0.16, num_points: 4096, crop_radius: 30.0, fc: false, log: false, pn: false}
    mode: batch_hard
    batch_size: 16
    epochs: 2
    lr: 0.0005
    max_tuples_per_epoch: 192
    val_stride: 8
    seed: 0
    device: cpu
  "SPVSoAP3D +FC":
    <<: *spv
    model_config: {cr: 0.16, num_points: 4096, crop_radius: 30.0, fc: true, log: false, pn: false}
  "SPVSoAP3D +FC+LOG":
    <<: *spv
    model_config: {cr: 0.16, num_points: 4096, crop_radius: 30.0, fc: true, log: true, pn: false}
  "SPVSoAP3D +FC+LOG+PN":
    <<: *spv
    model_config: {cr: 0.16, num_points: 4096, crop_radius: 30.0}
  "SPVSoAP3D +FC+LOG+PN, fixed row-frame features (not in the paper)":
    <<: *spv
    model_config: {cr: 0.16, num_points: 4096, crop_radius: 30.0, positional: true, log_eps: 0.1}
  "SPVSoAP3D LOG+PN, fixed row-frame features, no FC (the default model's config)":
    <<: *spv
    model_config: {cr: 0.16, num_points: 4096, crop_radius: 30.0, positional: true, log_eps: 0.1, fc: false}
  "LOGG3D-Net":
    <<: *spv
    model: logg3d
    model_config: {cr: 0.16, num_points: 4096, crop_radius: 30.0}
  PointNetVLAD:
    <<: *spv
    model: pointnetvlad
    model_config: {num_points: 4096}
  OverlapTransformer:
    <<: *spv
    model: overlap_transformer
    model_config: {}
  Scan Context:
    model: scancontext
r_th: 10.0
window: 100
