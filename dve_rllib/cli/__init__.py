"""The `rllib` command line: `rllib train file EXPERIMENT.yaml`.

Ray 2.60 removed RLlib's own CLI; `rllib.py` restores its `train file` form
and `experiment.py` reads and validates classic experiment YAML files.
"""
