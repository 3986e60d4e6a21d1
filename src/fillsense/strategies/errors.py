"""The error of a strategy that cannot run with its config."""


class StrategyError(ValueError):
    """A strategy that cannot run with this config; says what to do."""
