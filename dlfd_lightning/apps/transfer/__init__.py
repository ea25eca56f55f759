"""Transfer to new camera views: zero-shot, fine-tuned on k trials, from scratch (``transfer``)."""
