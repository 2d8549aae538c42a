"""What every stage runs on: the workspace (hashed manifests, locks, up-to-date checks), atomic files,
progress and logs, and the executors that run units in processes or on Dask."""
