"""Cross-validation by trial: the folds, their fits, the out-of-fold report (``cv``)."""
