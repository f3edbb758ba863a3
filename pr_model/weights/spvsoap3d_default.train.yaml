# The default SPVSoAP3D (pr_model/weights/spvsoap3d_default.pt, its validation history beside it)
# was trained with this config, seed included:
#   python scripts/default_model.py data  --root out/default_model    # the simulated sequences
#   python scripts/default_model.py train --root out/default_model --install
# (that is `pr-model train <the three training sequences> --config this file`). Differences from
# the paper, all for a 2-core CPU budget (about 25 minutes of training): cr 0.16 (paper 0.64:
# 8.9 M parameters, 35 MB, 3-4x slower per cloud), 4096 points (paper 10 000), in-batch hard
# mining (paper LazyTriplet), lr 5e-4 (paper 1e-4), 5 epochs of 1024 tuples (paper 50 full
# epochs). The run was planned for 8 epochs and stopped after the 5th, when validation recall@1
# had levelled off (0.558, 0.563); epochs are seeded by their number, so this 5-epoch config
# repeats that run.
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
