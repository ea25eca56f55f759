"""Evaluation: the paper's metrics, the trivial baselines, confidence bands and the plots of their errors."""
