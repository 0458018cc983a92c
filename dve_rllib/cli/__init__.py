"""The `rllib` command line.

One module per command group, listed in :data:`dve_rllib.cli.main.COMMANDS`:
``train`` (classic experiment YAML files, the CLI that Ray 2.60 removed),
``example`` (the tuned examples shipped with the package), ``evaluate``,
``results`` and ``analyze``. The commands are argparse and calls: the work
of ``train`` is :mod:`dve_rllib.experiments`, that of ``analyze`` is
:mod:`dve_rllib.analysis`. Flags shared by several commands come from the
parent parsers in :mod:`dve_rllib.cli.common`. Building the parser imports
no Ray: each command imports RLlib inside its handler, so ``rllib --help``
is fast. Nothing below ``dve_rllib.cli`` imports it.
"""
