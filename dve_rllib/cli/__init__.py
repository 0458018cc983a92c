"""The ``rllib`` command line: one module per command group (:data:`dve_rllib.cli.main.COMMANDS`).

The commands are argparse and calls into :mod:`dve_rllib.experiments` and
:mod:`dve_rllib.analysis`; building the parser imports no Ray.
"""
