"""Training: ``config`` (TrainConfig), ``loss`` (LazyTriplet, in-batch hard mining), ``data``
(tuple datasets and the segment-based validation split) and ``trainer`` (the loop)."""
