"""Applications on trained models, a room a job: cv, benchmark, transfer, deploy (the policies, ONNX) and lerobot."""
