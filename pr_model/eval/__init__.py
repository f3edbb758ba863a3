"""Evaluation protocol of the paper: recall@1 and recall@1% at r_th, range sweeps, cross-validation."""
