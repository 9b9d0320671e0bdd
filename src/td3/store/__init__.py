"""What a run leaves on disk: the run directory and its lock (``rundir``), atomic pickle-free checkpoints
(``checkpoint``), the CSV and TensorBoard logs and the progress bar (``logs``). Knows nothing of training."""
