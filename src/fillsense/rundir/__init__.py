"""The run directory read back: the scan of a sweep's runs and their grouping, a trained run
loaded, a sweep's outcome. Its files' names and columns are ``fillsense.formats.run_files``'s."""
