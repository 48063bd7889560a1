"""The experiment, the servers and the analysis of wand-teleop."""
