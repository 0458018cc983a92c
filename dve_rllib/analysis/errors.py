"""The error every analysis raises for bad input."""


class AnalysisError(Exception):
    """Bad input to an analysis: the message names the argument, path or key and the problem.

    The ``rllib`` commands turn it into one ``rllib: error:`` line and exit status 2.
    """
