"""Small utilities every floor uses: atomic writes, content digests, the config directory,
console quieting, config composition outside an app, plots and reliability statistics."""
