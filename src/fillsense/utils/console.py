"""A console a person can read: the commands print what they did (one line per finished job,
the ingestion's progress bar and summary, warnings that matter), while every detail (each
log line, Lightning's messages, library warnings) still goes to the run's log file
(``train.log``) and TensorBoard. ``hydra.verbose=true`` (or ``-v`` where a command has it)
brings the details back to the console."""

from __future__ import annotations

import logging
import sys

# Lightning writes through these loggers; it gives them a handler of their own (every line
# twice, beside the root's) where the root had none when it was imported.
LIGHTNING_LOGGERS = ("lightning.pytorch", "lightning.fabric", "lightning")


class _DetailsOnly(logging.Filter):
    """For console handlers: records below WARNING, and warnings raised through the
    ``warnings`` module (library deprecations and hints), stay in the log file."""

    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno >= logging.WARNING and record.name != "py.warnings"


def _is_console(handler: logging.Handler) -> bool:
    return isinstance(handler, logging.StreamHandler) and not isinstance(
        handler, logging.FileHandler
    )


def quiet_console(verbose: bool = False, lightning: bool = True) -> None:
    """Apply the console policy to the logging configured now (Hydra's job logging):
    Lightning's lines go once, through the root's handlers; unless ``verbose``, the console
    handlers show warnings and errors only, and library warnings go to the file only.
    ``lightning``: the command trains (Lightning is imported here, so that it has set its
    handlers up already)."""
    if lightning:
        import lightning.pytorch  # noqa: F401

    for name in LIGHTNING_LOGGERS:
        lg = logging.getLogger(name)
        for h in list(lg.handlers):
            if _is_console(h):
                lg.removeHandler(h)
        lg.propagate = True
    logging.captureWarnings(True)
    root = logging.getLogger()
    for h in root.handlers:
        if not _is_console(h):
            continue
        for f in [f for f in h.filters if isinstance(f, _DetailsOnly)]:
            h.removeFilter(f)
        if not verbose:
            h.addFilter(_DetailsOnly())
    if not root.handlers:  # no logging configured (a library user): warnings on stderr
        logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
