"""The synthetic needle-insertion dataset in the d-lfd layout: the rig, the scene, the motion, the writer."""
