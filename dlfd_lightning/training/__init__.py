"""Training: the command line's LightningCLI, its callbacks, and ensembles trained member by member."""
