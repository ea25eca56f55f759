"""A d-lfd folder written as a LeRobotDataset v3.0 (``export lerobot``)."""
