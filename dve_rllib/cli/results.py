"""``rllib results PATH... --out DIR``: the command of ``dve_rllib.analysis.results``."""

from __future__ import annotations

import argparse
import warnings
from typing import Any

from dve_rllib.cli import common

# analysis.results is imported inside run only: it loads pandas, which --help does not need.

DEFAULT_LAST_K = 3  # = dve_rllib.analysis.results.DEFAULT_LAST_K, without importing pandas

DESCRIPTION = """\
Collect training runs (Ray Tune trial dirs written by `rllib train file`) and
write the paper's Table 1 and learning curves.

Each PATH is a storage, experiment or trial directory; every directory under it
with params.json and result.json is one run. A run's cell is its game
(env_config.env_name), its variant (dve_value_head scalar: PPO; dve with
dve_cc_schedule off: DVE; otherwise Sparse DVE) and its seed (config seed, else
the trial directory name).

Final performance of a run = the means of episode return and length over its
last K reports of the chosen levels: --levels test (default, the paper's
generalisation protocol) uses the evaluation env runners on unseen levels,
--levels train the training env runners. Navigation efficiency = mean reward /
mean length (x 100 in the table). Cells are mean +/- sample std over seeds.

Writes DIR/table1.md, DIR/table1.csv and DIR/curves_<game>.png (mean over runs,
band = min to max over runs), each replaced atomically.
"""

EPILOG = """\
examples:
  rllib results results/ --out paper_results
  rllib results results/coinrun-ppo results/coinrun-dve results/coinrun-sparse-dve \\
      --out out --levels train --last 5
"""


def add_parser(commands: argparse._SubParsersAction) -> None:
    """Adds ``rllib results PATH [PATH ...] --out DIR [--levels] [--last K] [--skip-incomplete]``."""
    parser = commands.add_parser(
        "results",
        help="Table 1 and learning curves from training runs: rllib results PATH... --out DIR",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        parents=[
            common.out_dir_parent(),
            common.level_set_parent(
                "test", "test: evaluation on unseen levels (default); train: training levels"
            ),
        ],
    )
    parser.add_argument(
        "paths", nargs="+", metavar="PATH", help="storage, experiment or trial directory"
    )
    parser.add_argument(
        "--last",
        type=common.positive_int,
        default=DEFAULT_LAST_K,
        metavar="K",
        help="final performance = mean of a run's last K reports (default %(default)s)",
    )
    parser.add_argument(
        "--skip-incomplete",
        action="store_true",
        help="skip, with a warning, runs with no results yet or that never reported the "
        "chosen levels, instead of failing",
    )
    parser.set_defaults(func=run)


def _show_warning(
    message: Warning | str,
    category: type[Warning],
    filename: str,
    lineno: int,
    file: Any = None,
    line: str | None = None,
) -> None:
    """warnings.showwarning for the command: one `rllib: warning:` line, without source location."""
    common.print_warning(message)


def run(args: argparse.Namespace) -> int:
    """``rllib results``: load, tabulate, plot, print. AnalysisError propagates to ``rllib``."""
    from dve_rllib.analysis.results import ResultsWarning, table1_markdown, tabulate

    with warnings.catch_warnings():
        warnings.simplefilter("always", ResultsWarning)
        warnings.showwarning = _show_warning
        results = tabulate(
            args.paths,
            args.out,
            levels=args.levels,
            last_k=args.last,
            skip_incomplete=args.skip_incomplete,
            log=print,
        )
    print()
    print(table1_markdown(results.table))
    print("wrote:")
    for path in results.written:
        print(f"  {path}")
    return common.EXIT_OK
