"""Weights tools: datasets, training, evaluation and weight export (uses the engine)."""
