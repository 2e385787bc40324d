"""Sub-commands of ``cbf-marl`` (see :mod:`cbf_marl.cli`)."""
