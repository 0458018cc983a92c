"""Each of the paper's tables as one command, at the tiny scale, end to end on the session's cluster.

``tuned_examples/table1.yaml`` with its two documented overrides trains every
game x variant (one seed) for one iteration, and ``rllib results`` renders
Table 1 and the curves from its storage path; ``tuned_examples/
navigation_table.yaml`` on exported MiniWorld kitchens trains every method,
and ``rllib analyze navigation-select`` renders the paper's navigation rows.
Real ProcGen, MiniWorld, Ray Tune and RLlib throughout; the commands that
start no Ray (results, navigation-select) run in this process.
"""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from dve_rllib.navigation.tables import PAPER_TABLE, pooled_name
from dve_rllib.tuned_examples import generate
from dve_rllib.variants import PAPER_GAMES, VARIANT_LABELS, VARIANT_SLUGS
from tests.cli.in_process import rllib as rllib_in_process

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]


def rllib(*args: str, cluster=None, timeout: int = 900) -> subprocess.CompletedProcess:
    address = ["--ray-address", cluster.address] if cluster is not None else []
    return subprocess.run(
        [sys.executable, "-m", "dve_rllib.cli.main", *args, *address],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=REPO,
    )


def test_table1_at_the_tiny_scale_renders_every_game_and_variant(ray_cluster, tmp_path, capsys):
    storage, out = tmp_path / "table1", tmp_path / "out"
    done = rllib(
        "train",
        "file",
        "tuned_examples/table1.yaml",
        "--storage-path",
        str(storage),
        "--stop",
        json.dumps(generate.TABLE1_TINY_STOP),
        "--config",
        json.dumps(generate.TABLE1_TINY_CONFIG),
        cluster=ray_cluster,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    experiments = sorted(p.name for p in storage.iterdir() if p.is_dir() and p.name[0] != ".")
    assert experiments == sorted(generate.table1_experiments())

    status, _, err = rllib_in_process(capsys, "results", str(storage), "--out", str(out))
    assert status == 0, err[-3000:]
    with (out / "table1.csv").open() as stream:
        rows = list(csv.DictReader(stream))
    # Rows: the 8 games in the paper's order; one run (seed 0) in every cell.
    assert [r["game"] for r in rows] == list(PAPER_GAMES)
    assert [r["class"] for r in rows] == ["1"] * 4 + ["2"] * 4
    for row in rows:
        for slug in VARIANT_SLUGS:
            assert row[f"total_reward_{slug}_n"] == "1", (row["game"], slug)
            total_reward = float(row[f"total_reward_{slug}_mean"])
            assert math.isfinite(total_reward), (row["game"], slug)
            # FruitBot penalises the non-fruit it eats; the other seven games pay >= 0.
            assert row["game"] == "fruitbot" or total_reward >= 0.0, (row["game"], slug)
    markdown = (out / "table1.md").read_text().splitlines()
    header = (
        "| Class | Environment | "
        + " | ".join(
            [f"Total Reward: {v}" for v in VARIANT_LABELS]
            + [f"Nav. Efficiency [×1e-2]: {v}" for v in VARIANT_LABELS]
        )
        + " |"
    )
    start = markdown.index(header)
    body = markdown[start + 2 : start + 10]
    assert [line.split(" | ")[1] for line in body] == [
        "CoinRun",
        "CaveFlyer",
        "Climber",
        "Jumper",
        "Plunder",
        "DodgeBall",
        "FruitBot",
        "StarPilot",
    ]
    assert body[0].startswith("| Class 1 |") and body[4].startswith("| Class 2 |")
    assert all(line.count("|") == 9 for line in body)
    assert sorted(p.name for p in out.glob("curves_*.png")) == sorted(
        f"curves_{game}.png" for game in PAPER_GAMES
    )


@pytest.fixture(scope="module")
def exported_kitchens(tmp_path_factory):
    """The tiny navigation table's scenes in SAVN's offline format (frames only)."""
    data = tmp_path_factory.mktemp("miniworld_offline")
    done = rllib(
        "navigation",
        "export-miniworld",
        "--out",
        str(data),
        "--no-features",
        "--frame-width",
        "32",
        "--frame-height",
        "32",
        "--scenes",
        *generate.NAVIGATION_TABLE_TINY_EXPORT,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return data


def test_the_navigation_table_at_the_tiny_scale_renders_the_papers_rows(
    ray_cluster, exported_kitchens, tmp_path, capsys
):
    # The documented override, with the export where this test wrote it.
    config = json.loads(
        json.dumps(generate.NAVIGATION_TABLE_TINY_CONFIG).replace(
            json.dumps(generate.NAVIGATION_TABLE_TINY_DATA), json.dumps(str(exported_kitchens))
        )
    )
    storage, out = tmp_path / "navtable", tmp_path / "out"
    done = rllib(
        "train",
        "file",
        "tuned_examples/navigation_table.yaml",
        "--storage-path",
        str(storage),
        "--stop",
        json.dumps(generate.NAVIGATION_TABLE_TINY_STOP),
        "--config",
        json.dumps(config),
        cluster=ray_cluster,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    names = list(generate.navigation_table_experiments())  # the paper's row order
    assert sorted(p.name for p in storage.iterdir() if p.is_dir() and p.name[0] != ".") == sorted(
        names
    )

    status, _, err = rllib_in_process(
        capsys,
        "analyze",
        "navigation-select",
        *(str(storage / name) for name in names),
        "--episodes",
        "2",
        "--num-envs",
        "2",
        "--out",
        str(out),
    )
    assert status == 0, err[-3000:]
    report = json.loads((out / "navigation_select.json").read_text())
    # Each run is named after the paper's row its algorithm and critic make.
    assert [pooled_name(t) for t in report["trials"]] == list(PAPER_TABLE)
    assert all(
        t["test"]["split"] == "test" and t["test"]["episodes"] == 2 for t in report["trials"]
    )
    lines = (out / "navigation_select.md").read_text().splitlines()
    start = lines.index(
        "| Agent | Runs | SPL (%) | Success (%) | Total Reward | Paper SPL (%) "
        "| Paper Success (%) | Paper Total Reward |"
    )
    rows = lines[start + 2 : start + 6]
    for row, trial in zip(rows, report["trials"], strict=True):
        test, paper = trial["test"], PAPER_TABLE[pooled_name(trial)]
        assert row == (
            f"| {pooled_name(trial)} | 1 | {100 * test['spl']:.1f} | {100 * test['success']:.1f} "
            f"| {test['total_reward']:.3f} | {paper[0]} | {paper[1]} | {paper[2]} |"
        )
