"""Sub-commands of the ``cbf-marl`` CLI (:mod:`cbf_marl.cli`), one module each."""


class CLIError(Exception):
    """A user error: printed as one line on stderr, exit code 2, no traceback."""
