"""Parameter sweeps of a study design with simulated participants, on a Dask cluster, and their
report (``wand-teleop sweep``)."""
