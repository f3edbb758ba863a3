# Stage 2 of the default SPVSoAP3D (pr_model/weights/spvsoap3d_default.pt, its validation
# history beside it), seed included. The backbone starts from stage 1, the paper's model trained
# alone (spvsoap3d_backbone.train.yaml; its weights and BatchNorm statistics, init_backbone):
#   python scripts/default_model.py data  --root out/default_model    # the simulated sequences
#   python scripts/default_model.py train --root out/default_model --install
# (stage 2 is `pr-model train <the six training sequences> --config this file --set
# init_backbone=<stage 1's best.pt>`). The shipped weights are one run of that `train` command,
# both stages, on 2026-12-25 (57 minutes on 2 CPU cores), on single scans of three dense
# sequences and merged sub-maps of three OS-16 ones. The installed checkpoint is stage 2's
# best.pt after one epoch (validation recall@1 of both stages in its history beside it).
# Differences from the paper, all for a 2-core CPU budget or measured on the simulated rows
# (README, "The default model"): neg_radius 0 (paper 10 m: a scan of the next row, 1.7 m away,
# is a negative too, since the protocol counts retrieving it as a miss), cr 0.16 (paper 0.64), 4096 points
# (paper 10 000), each cloud in its row frame with the fixed row-frame features pooled beside the
# learned ones (positional, not in the paper), log eps 0.1 (a regularised matrix logarithm), no FC
# (the paper's ablation row LOG + PN: the descriptor is the power-normalised log F-bar, 80 x 80),
# in-batch hard mining (paper LazyTriplet), margin 0.1 (paper 0.5), one epoch of 512 tuples (paper
# 50 full epochs) at lr 5e-4 (paper 1e-4). Voxels are the paper's 0.1 m.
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
epochs: 1
lr: 0.0005
margin: 0.1
neg_radius: 0
max_tuples_per_epoch: 512
val_stride: 4
seed: 0
device: cpu
