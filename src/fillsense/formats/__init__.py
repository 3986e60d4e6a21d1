"""The floor: the formats, each with one owner, as plain modules (the standard library and
numpy only) that every other floor reads and writes by: ``run_files`` (a run directory's files
and predictions.csv's columns), ``cache_files`` (the sample cache's files and index.csv's
columns), ``batch_keys`` (a batch's keys beside its senses), ``inert_keys`` (the config keys
that change no result) and ``legacy_keys`` (older runs' config keys)."""
