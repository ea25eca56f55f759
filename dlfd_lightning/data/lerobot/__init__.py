"""LeRobotDataset v3.0: its layout, a reader serving it as trials, and the writer of the export."""
