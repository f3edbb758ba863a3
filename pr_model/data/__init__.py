"""Training and evaluation data: tuples with the paper's constraints, sequences and samplers."""
