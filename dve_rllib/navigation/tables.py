"""The paper's navigation table of a selection report (``navigation_select.md``).

:func:`selection_markdown` writes the pooled rows (each agent's runs, mean ±
sample std), each run beside the paper's numbers of its method
(:func:`paper_method`), SAVN's buckets and the selection on val.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dve_rllib.analysis.outputs import markdown_table
from dve_rllib.navigation import metrics
from dve_rllib.navigation.evaluate import BASE_NAMES

#: The paper's navigation table (AI2-THOR, SAVN's test split): SPL %, success %, total
#: reward, its four rows in its order. "Dynamic": the DVE critic with L_CC.
PAPER_TABLE = {
    "A3C": (14.3, 31.8, 1.413),
    "Dynamic A3C": (15.4, 36.5, 1.638),
    "SAVN": (15.19, 37.1, 1.652),
    "Dynamic SAVN": (14.81, 38.7, 1.824),
}


def paper_method(algorithm: str, config: Mapping[str, Any]) -> str | None:
    """The paper's row a run belongs to, from its algorithm and ``dve_value_head``; else None.

    DVEIMPALA with the scalar critic is A3C and with the DVE critic Dynamic
    A3C; SAVN likewise SAVN and Dynamic SAVN. Other algorithms (DVEPPO) have
    no row in the paper's navigation table.
    """
    base = BASE_NAMES.get(algorithm)
    head = config.get("dve_value_head")
    if head not in ("scalar", "dve"):
        return None
    method = base if head == "scalar" else f"Dynamic {base}"
    return method if method in PAPER_TABLE else None


def _percent(report: Mapping[str, Any], key: str) -> str:
    value = report.get(key)
    return "–" if value is None else f"{100 * value:.1f}"


def _paper_rows(trials: Sequence[Mapping[str, Any]]) -> list[tuple[str, ...]]:
    """The main table: the paper's four rows in its order, each run beside its method's numbers.

    A method with no run keeps its row ("no run"), so the table always shows
    the paper's four; runs of no paper method (e.g. DVEPPO) come last.
    """
    rows = []

    def measured(t: Mapping[str, Any]) -> tuple[str, str, str]:
        test = t["test"]
        return _percent(test, "spl"), _percent(test, "success"), f"{test['total_reward']:.3f}"

    for method, (spl, success, reward) in PAPER_TABLE.items():
        paper = (f"{spl}", f"{success}", f"{reward}")
        runs = [t for t in trials if t.get("method") == method]
        for t in runs:
            rows.append((method, t["label"], *measured(t), *paper))
        if not runs:
            rows.append((method, "no run", "–", "–", "–", *paper))
    for t in trials:
        if t.get("method") not in PAPER_TABLE:
            rows.append(("–", t["label"], *measured(t), "–", "–", "–"))
    return rows


#: The paper's navigation metrics: (key of a test report, column header, scale, digits).
_TABLE_METRICS = (
    ("spl", "SPL (%)", 100.0, 1),
    ("success", "Success (%)", 100.0, 1),
    ("total_reward", "Total Reward", 1.0, 3),
)


def pooled_name(trial: Mapping[str, Any]) -> str:
    """The row a trial's test result is pooled into: its paper method where it has one
    (``method``), else its agent label without the trial name (``agent``), else its label."""
    return trial.get("method") or trial.get("agent") or trial["label"]


def agent_rows(report: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The paper's rows: per agent (its runs pooled, e.g. the seeds), mean and sample std.

    Each row: ``agent``, ``runs`` and, per metric of the paper's table
    (spl, success, total_reward, on test, at the selected checkpoints),
    ``<metric>_mean`` and ``<metric>_std`` (ddof 1; NaN for one run). Agents
    in the order of their first run.
    """
    by_agent: dict[str, list[Mapping[str, Any]]] = {}
    for trial in report["trials"]:
        by_agent.setdefault(pooled_name(trial), []).append(trial["test"])
    rows = []
    for agent, tests in by_agent.items():
        row: dict[str, Any] = {"agent": agent, "runs": len(tests)}
        for key, _, _, _ in _TABLE_METRICS:
            values = np.array([float(t[key]) for t in tests])
            row[f"{key}_mean"] = float(values.mean())
            row[f"{key}_std"] = float(values.std(ddof=1)) if len(values) > 1 else float("nan")
        rows.append(row)
    return rows


def _mean_std(row: Mapping[str, Any], key: str, scale: float, digits: int) -> str:
    mean, std = scale * row[f"{key}_mean"], scale * row[f"{key}_std"]
    return f"{mean:.{digits}f}" if row["runs"] == 1 else f"{mean:.{digits}f} ± {std:.{digits}f}"


def selection_markdown(report: Mapping[str, Any]) -> str:
    """The paper's navigation table (test results of the selected checkpoints) and SAVN's buckets."""
    trials = report["trials"]
    main = markdown_table(
        (
            "Method",
            "Agent",
            "SPL (%)",
            "Success (%)",
            "Total Reward",
            "Paper SPL (%)",
            "Paper Success (%)",
            "Paper Total Reward",
        ),
        _paper_rows(trials),
        align="llrrrrrr",
    )
    buckets = [metrics.bucket_name(b) for b in metrics.BUCKETS]
    bucket_header = ["Agent"]
    for name in buckets:
        bucket_header += [f"SPL {name} (%)", f"Success {name} (%)"]
    bucket_rows = []
    for t in trials:
        row = [t["label"]]
        for name in buckets:
            row += [_percent(t["test"], f"{name}/spl"), _percent(t["test"], f"{name}/success")]
        bucket_rows.append(row)
    chosen = markdown_table(
        ("Agent", "Chosen checkpoint", "Val SPL (%)", "Val Success (%)", "Checkpoints"),
        [
            (
                t["label"],
                Path(t["chosen"]).name,
                _percent(t["chosen_val"], "spl"),
                _percent(t["chosen_val"], "success"),
                len(t["val"]),
            )
            for t in trials
        ],
        align="llrrr",
    )
    first = trials[0]["test"]
    pooled = agent_rows(report)
    by_agent = markdown_table(
        (
            "Agent",
            "Runs",
            *(header for _, header, _, _ in _TABLE_METRICS),
            *(f"Paper {header}" for _, header, _, _ in _TABLE_METRICS),
        ),
        [
            (
                row["agent"],
                row["runs"],
                *(_mean_std(row, key, scale, digits) for key, _, scale, digits in _TABLE_METRICS),
                *(str(v) for v in PAPER_TABLE.get(row["agent"], ("–",) * len(_TABLE_METRICS))),
            )
            for row in pooled
        ],
        align="lr" + "r" * 2 * len(_TABLE_METRICS),
    )
    return "\n".join(
        [
            "## Navigation: test split, checkpoint selected on val",
            "",
            f"{first['episodes']} test episodes per agent (seed {report['seed']}, "
            f"{'sampled' if report['explore'] else 'greedy'} actions); the checkpoint with the "
            "best val success (ties: SPL, then the earliest).",
            "",
            "### The paper's rows: each agent's runs pooled (mean ± sample std over runs)",
            "",
            by_agent,
            "",
            "Method: the paper's row, from each run's algorithm and critic (DVEIMPALA: A3C, "
            "SAVN: SAVN; a DVE critic: Dynamic). The paper's numbers are on AI2-THOR "
            "(SAVN's test split, 12 asynchronous workers).",
            "",
            "### Each run",
            "",
            main,
            "",
            "### SAVN's buckets (episodes with shortest path length L >= 1 and >= 5)",
            "",
            markdown_table(bucket_header, bucket_rows, align="l" + "r" * 2 * len(buckets)),
            "",
            "### Selection on val",
            "",
            chosen,
            "",
        ]
    )
