"""Training: losses, tuple datasets and the training loop."""
