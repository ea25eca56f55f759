"""Applications on the trained models: the benchmark, transfer to new views and the streaming policy."""
