# Stage 1 of the default SPVSoAP3D (see spvsoap3d_default.train.yaml, stage 2): the paper's model
# (SoAP, log, power norm, FC 256) trained alone, so that its backbone learns features of its own
# before the default model pools them beside the fixed row-frame features. Only the backbone's
# weights and BatchNorm statistics are carried into stage 2 (init_backbone). Run on 2026-12-25 for
# the shipped weights, on the six training sequences of scripts/default_model.py (merged OS-16
# sub-maps among them): validation recall@1 0.371 -> 0.666 in 42 minutes. (On 2026-12-21, on the
# three dense ones: 0.333 -> 0.557, test recall@1 0.549 on its own.) At a 2-core CPU budget: cr 0.16
# (paper 0.64), 4096 points (paper 10 000), in-batch hard mining (paper LazyTriplet), lr 5e-4
# (paper 1e-4), 5 epochs of 1024 tuples (paper 50 full epochs).
model: spvsoap3d
model_config:
  cr: 0.16
  num_points: 4096
mode: batch_hard
batch_size: 16
epochs: 5
lr: 0.0005
max_tuples_per_epoch: 1024
val_stride: 4
seed: 0
device: cpu
