"""Evaluation: ``metrics`` (recall@k and recall@1% as pure functions) and ``protocol``
(describing sequences, range sweeps, leave-one-out cross-validation tables)."""
