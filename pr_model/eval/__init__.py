"""Evaluation: ``metrics`` (recall@k and recall@1% as pure functions), ``protocol`` (describing a
sequence, its queries and database, recall per sequence), ``range_sweep`` (the paper's Fig. 5)
and ``cross_validation`` (leave-one-out, the paper's Table III)."""
