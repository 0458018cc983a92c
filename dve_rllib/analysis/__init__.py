"""The paper's evaluation and analyses: results tables, the testbed study, value clusters.

Each command module exposes ``register_cli(subcommands)``, which adds its
``rllib`` subcommand; the commands raise :class:`AnalysisError` for bad input
(a missing path, an empty run directory, a checkpoint of the wrong kind),
which the CLI turns into one message and exit status 2.
"""


class AnalysisError(Exception):
    """Bad input to an analysis command: the message names the path/key and the problem."""
