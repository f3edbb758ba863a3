# The default SPVSoAP3D (pr_model/weights/spvsoap3d_default.pt, its validation history beside it)
# was trained with this config, seed included:
#   python scripts/default_model.py data  --root out/default_model    # the simulated sequences
#   python scripts/default_model.py train --root out/default_model --install
# (that is `pr-model train <the three training sequences> --config this file`). The installed
# checkpoint is best.pt: epoch 1 (validation recall@1 0.934 before training, 0.936 after epoch 1
# and again after epoch 2; a tie keeps the earlier epoch). Differences from the paper, all for a
# 2-core CPU budget or measured on the simulated rows (README, "The default model"): cr 0.16
# (paper 0.64), 4096 points (paper 10 000), each cloud in its row frame with the fixed row-frame
# features pooled beside the learned ones (positional, not in the paper), log eps 0.1 (a
# regularised matrix logarithm), no FC (the paper's ablation row LOG + PN: the descriptor is the
# power-normalised log F-bar, 80 x 80), in-batch hard mining (paper LazyTriplet), margin 0.1
# (paper 0.5), epochs of 512 tuples (paper 50 full epochs) at lr 5e-4 (paper 1e-4). Voxels are
# the paper's 0.1 m. On the test sequences the network scores the same as its untrained start
# (README): at this budget training does not yet add to what the fixed features and the row
# frame give.
model: spvsoap3d
model_config:
  cr: 0.16
  num_points: 4096
  voxel_size: 0.1
  positional: true
  log_eps: 0.1
  fc: false
mode: batch_hard
batch_size: 16
epochs: 2
lr: 0.0005
margin: 0.1
max_tuples_per_epoch: 512
val_stride: 4
seed: 0
device: cpu
