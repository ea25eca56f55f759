"""The d-lfd release: its folder layout, the sync rule of frames to samples, and the reader of a trial."""
