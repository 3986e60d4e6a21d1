"""Names of the files in a run directory that more than one app reads (train writes them,
report reads them; both without importing each other)."""

# A run that failed: the error and traceback. A sweep job's failure stays beside its config.
FAILURE_MARKER = "FAILED.txt"
