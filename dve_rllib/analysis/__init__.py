"""The paper's evaluation and analyses, as functions with typed arguments.

One module per subject: ``evaluate`` (metrics of a checkpoint; RLlib's own
evaluation for other algorithms), ``results`` (Tune run dirs -> Table 1 and
learning curves), ``true_values`` (per-level fine-tuned critic heads and the
``.npz`` file), ``value_clusters`` (Fig. 1 and the AIC choice of N_b, with
the GMMs of ``mixtures``), ``decomposition`` (the state-space decomposition);
under them ``figures`` and ``outputs`` (all-or-nothing writing, JSON, PNG,
Markdown). The ``rllib`` commands that call them are in ``dve_rllib.cli``.

Bad input raises :class:`AnalysisError`, naming the argument or path and the
problem. Importing this package imports neither Ray nor torch.
"""

from __future__ import annotations

from dve_rllib.analysis.errors import AnalysisError
from dve_rllib.analysis.outputs import (
    check_out_dir,
    markdown_table,
    prepare_out_dir,
    write_file,
    write_files,
)

__all__ = [
    "AnalysisError",
    "check_out_dir",
    "markdown_table",
    "prepare_out_dir",
    "write_file",
    "write_files",
]
