"""Files in and out: the checkpoint format, weights files, the zoo's store, conversion of old checkpoints."""
