"""A3C against Dynamic A3C on a fixed small navigation task, with the same settings and seeds.

Resumable rounds of training and validation per method and seed within a
wall-clock budget; writes ``OUT/curves.png``, ``OUT/table.md`` (the final table
and the verdict) and ``OUT/summary.json``. The design (task, methods, seeds,
budget, resume, outputs) is in docs/navigation.md, "A3C against Dynamic A3C:
the study".

    python benchmarks/navigation_study.py --out benchmarks/out/navigation_study
    python benchmarks/navigation_study.py --out /tmp/s --hours 0.05 --chunk 240 --eval-episodes 6
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import signal
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

#: The fixed task: MiniWorld scene names (exported under SAVN's names) and targets.
TRAIN_SCENES = (
    "miniworld_kitchen_1",
    "miniworld_kitchen_2",
    "miniworld_kitchen_3",
    "miniworld_kitchen_4",
)
VAL_SCENES = ("miniworld_kitchen_21", "miniworld_kitchen_23")
TARGETS = ("Fridge", "Microwave", "Toaster")
FRAME = {"frame_width": 32, "frame_height": 32}
DEFAULT_METHODS = ("a3c", "dve_a3c")
DEFAULT_SEEDS = (0, 1, 2)
METRICS = ("success", "spl", "total_reward")


# ---------------------------------------------------------------- bookkeeping (pure)


def run_name(method: str, seed: int) -> str:
    return f"{method}-s{seed}"


def new_run_state(method: str, seed: int) -> dict[str, Any]:
    """A run before its first chunk: no env steps, no evaluation, no checkpoint."""
    return {"method": method, "seed": seed, "env_steps": 0, "evals": [], "checkpoint": None}


def next_run(states: Sequence[Mapping[str, Any]]) -> tuple[int, bool]:
    """(index of the run to train next, whether that starts a new round).

    The run with the fewest finished chunks goes first (ties: plan order), so
    all runs stay within one chunk of each other and a killed study picks up
    the round it was in. When every run has the same count, the next chunk of
    the first run opens a new round.
    """
    if not states:
        raise ValueError("no runs")
    counts = [len(s["evals"]) for s in states]
    index = counts.index(min(counts))
    return index, len(set(counts)) == 1


def sampled_env_steps(result: Mapping[str, Any]) -> int:
    """Env steps an iteration's result reports: 0 if missing or NaN.

    RLlib reports NaN for an iteration that received no sample (seen here
    under load: an IMPALA iteration can end before the env runner's first
    fragment arrives).
    """
    sampled = result.get("env_runners", {}).get("num_env_steps_sampled")
    return int(sampled) if sampled is not None and math.isfinite(sampled) else 0


def used_seconds(states: Sequence[Mapping[str, Any]]) -> float:
    """Wall time of every finished chunk (training, saving, evaluating) of every run.

    Kept in the runs' states, so a resumed study counts what it did before
    the kill; a chunk cut short by the kill is not counted (it is redone).
    """
    return sum(e["wall_s"] for s in states for e in s["evals"])


def round_seconds(states: Sequence[Mapping[str, Any]]) -> list[float]:
    """Wall time of each round that every run finished: the sum of its chunks."""
    rounds = min((len(s["evals"]) for s in states), default=0)
    return [sum(s["evals"][k]["wall_s"] for s in states) for k in range(rounds)]


def round_fits(states: Sequence[Mapping[str, Any]], budget_s: float) -> bool:
    """Whether a new round is expected to end within the budget.

    The expectation is the longest of the last three rounds (rounds slow
    down little: the chunks are equal); the first round always starts.
    """
    used, rounds = used_seconds(states), round_seconds(states)
    if not rounds:
        return used < budget_s
    return used + max(rounds[-3:]) <= budget_s


def aggregate(states: Sequence[Mapping[str, Any]], methods: Sequence[str]) -> dict[str, Any]:
    """Per method and round: env steps, and mean / min / max / std over seeds of each metric.

    Only rounds that every run of the method finished count (a study killed
    mid-round shows the rounds all its seeds have).
    """
    out: dict[str, Any] = {}
    for method in methods:
        runs = [s for s in states if s["method"] == method]
        if not runs:
            continue
        rounds = min(len(s["evals"]) for s in runs)
        curve = []
        for k in range(rounds):
            evals = [s["evals"][k] for s in runs]
            point: dict[str, Any] = {
                "round": k + 1,
                "env_steps": sum(e["env_steps"] for e in evals) / len(evals),
                "seeds": len(evals),
            }
            for metric in METRICS:
                values = [float(e[metric]) for e in evals]
                mean = sum(values) / len(values)
                var = (
                    sum((v - mean) ** 2 for v in values) / (len(values) - 1)
                    if len(values) > 1
                    else math.nan
                )
                point[metric] = {
                    "mean": mean,
                    "min": min(values),
                    "max": max(values),
                    "std": math.sqrt(var),
                }
            curve.append(point)
        out[method] = curve
    return out


def final_rows(curves: Mapping[str, Any]) -> tuple[int, list[dict[str, Any]]]:
    """(round, one row per method) at the last round that every method finished; (0, []) if none."""
    if not curves or not all(curves.values()):
        return 0, []
    rounds = min(len(c) for c in curves.values())
    return rounds, [{"method": m, **curves[m][rounds - 1]} for m in curves]


def verdict(rows: Sequence[Mapping[str, Any]], labels: Mapping[str, str], conditions: str) -> str:
    """One paragraph: which method is ahead on val success and SPL, or a null result.

    A difference counts only if the seed ranges (min to max) of the two
    methods do not overlap and the means differ by more than both seed
    standard deviations; anything else is reported as no measurable
    difference. With 3 seeds this is a coarse test, and the paragraph says
    so.
    """
    if len(rows) < 2:
        return f"Not enough finished rounds for a comparison ({conditions})."
    a, b = rows[0], rows[1]
    name_a, name_b = labels.get(a["method"], a["method"]), labels.get(b["method"], b["method"])
    steps = f"{a['env_steps']:,.0f} ({name_a}) and {b['env_steps']:,.0f} ({name_b})"
    parts = []
    for metric, title in (("success", "val success"), ("spl", "val SPL")):
        ma, mb = a[metric], b[metric]
        diff = mb["mean"] - ma["mean"]
        spread = max(s for s in (ma["std"], mb["std"], 0.0) if not math.isnan(s))
        separated = mb["min"] > ma["max"] or ma["min"] > mb["max"]
        numbers = (
            f"{title} {100 * mb['mean']:.1f}% for {name_b} against {100 * ma['mean']:.1f}% "
            f"for {name_a}"
        )
        if separated and abs(diff) > spread:
            better = name_b if diff > 0 else name_a
            parts.append(f"{numbers}: {better} ahead, the seed ranges do not overlap")
        else:
            parts.append(
                f"{numbers}: no measurable difference (seed ranges overlap or the "
                "gap is within the seeds' spread)"
            )
    null = all("no measurable difference" in p for p in parts)
    head = "Null result. " if null else ""
    return (
        f"{head}After {steps} env steps per run, means over seeds ({conditions}): "
        + "; ".join(parts)
        + f". {min(a['seeds'], b['seeds'])} seed(s) per method make this a coarse comparison; "
        "it says nothing of the paper's AI2-THOR scale (millions of episodes)."
    )


def table_markdown(
    rows: Sequence[Mapping[str, Any]], labels: Mapping[str, str], round_: int
) -> str:
    """The final table: per method, mean +- sample std over seeds at round ``round_``."""
    lines = [
        "| Method | Seeds | Env steps per run | Val success (%) | Val SPL (%) | Total reward |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for row in rows:
        cells = []
        for metric, scale, digits in (("success", 100, 1), ("spl", 100, 1), ("total_reward", 1, 3)):
            m = row[metric]
            text = f"{scale * m['mean']:.{digits}f}"
            if not math.isnan(m["std"]):
                text += f" ± {scale * m['std']:.{digits}f}"
            cells.append(text)
        label = labels.get(row["method"], row["method"])
        lines.append(
            f"| {label} | {row['seeds']} | {row['env_steps']:,.0f} | " + " | ".join(cells) + " |"
        )
    return f"Round {round_} (the last one every run finished):\n\n" + "\n".join(lines) + "\n"


# ---------------------------------------------------------------- files


def write_json(path: Path, data: Any) -> None:
    """Replaces ``path`` by rename, so a kill leaves the old file or the new one."""
    temporary = path.with_name(path.name + ".tmp")
    temporary.write_text(json.dumps(data, indent=2))
    os.replace(temporary, path)


def load_states(out: Path, methods: Sequence[str], seeds: Sequence[int]) -> list[dict[str, Any]]:
    states = []
    for method in methods:
        for seed in seeds:
            path = out / "runs" / run_name(method, seed) / "state.json"
            states.append(
                json.loads(path.read_text()) if path.is_file() else new_run_state(method, seed)
            )
    return states


def check_plan(out: Path, plan: Mapping[str, Any]) -> None:
    """A study resumed with other settings would mix incomparable runs: refuse it."""
    path = out / "study.json"
    if path.is_file():
        saved = json.loads(path.read_text()).get("plan")
        if saved != plan:
            changed = sorted(k for k in plan if saved is None or saved.get(k) != plan[k])
            raise SystemExit(
                f"navigation_study: {path}: saved with other settings ({', '.join(changed)}); "
                "use the same options, or another --out"
            )


# ---------------------------------------------------------------- training


def savn_name(scene: str) -> str:
    """SAVN's name of a MiniWorld scene (the export's folder): miniworld_kitchen_21 -> FloorPlan21_physics."""
    from dve_rllib.navigation import task
    from dve_rllib.navigation.backends.miniworld.scenes import parse_scene_name

    return task.scene_name(*parse_scene_name(scene))


def run_config(method: str, seed: int, data_dir: Path) -> tuple[str, dict[str, Any]]:
    """(algorithm, experiment config) of one run: the method's paper config at a 2-CPU scale.

    The method's own keys (critic, algorithm, SAVN's adaptation) come from its
    paper-scale tuned example; the scale (1 env runner x 4 envs, 30-step
    fragments, 120-step batches, lr 1e-3, the small CNN-LSTM) from
    miniworld_nav_short.yaml, the same for every method.
    """
    from dve_rllib.tuned_examples.generate import navigation_short, navigation_variant

    [paper] = navigation_variant("miniworld", method)[2].values()
    [short] = navigation_short()[1].values()
    config = {k: v for k, v in paper["config"].items() if not k.startswith("evaluation")}
    for key in SCALE_KEYS:
        config[key] = short["config"][key]
    # The sequence length stays the method's (SAVN's holds a whole episode).
    config["model_config"] = paper["config"]["model_config"] | {
        k: v for k, v in short["config"]["model_config"].items() if k != "max_seq_len"
    }
    offline = {
        "backend": "savn_offline",
        "data_dir": str(data_dir),
        "images_file_name": "images.hdf5",
        "room_types": ["kitchen"],
        "targets": list(TARGETS),
        "scene_sampling": "savn",
    }
    config["env_config"] = {
        **offline,
        "split": "train",
        "scenes": [savn_name(s) for s in TRAIN_SCENES],
    }
    config["seed"] = seed
    return paper["run"], config


#: The keys that set a run's scale, taken from miniworld_nav_short.yaml for every method.
SCALE_KEYS = (
    "num_learners",
    "num_env_runners",
    "num_envs_per_env_runner",
    "rollout_fragment_length",
    "train_batch_size_per_learner",
    "lr",
)


def val_env_config() -> dict[str, Any]:
    return {"scenes": [savn_name(s) for s in VAL_SCENES]}


def train_chunk(
    state: dict[str, Any], data_dir: Path, run_dir: Path, target: int, eval_episodes: int
) -> None:
    """Trains one run to ``target`` env steps from its checkpoint, saves, evaluates on val."""
    from dve_rllib.experiments.build import build_algorithm_config, resolve_algorithm
    from dve_rllib.navigation.evaluate import evaluate_navigation

    algorithm, settings = run_config(state["method"], state["seed"], data_dir)
    config = build_algorithm_config(
        resolve_algorithm(algorithm, "navigation_study"), "navigation", settings
    )
    start = time.perf_counter()
    algo = config.build_algo()
    try:
        if state["checkpoint"]:
            algo.restore_from_path(str(run_dir / state["checkpoint"]))
        steps = state["env_steps"]
        # At least one iteration: an IMPALA iteration lasts at least
        # min_time_s_per_iteration (10 s) and may overshoot a small chunk.
        while True:
            result = algo.train()
            steps += sampled_env_steps(result)
            if steps >= target:
                break
        name = f"checkpoint_{len(state['evals']) + 1:04d}"
        if (run_dir / name).exists():  # left by a kill before state.json named it
            shutil.rmtree(run_dir / name)
        algo.save_to_path(str(run_dir / name))
    finally:
        algo.stop()
    report, _ = evaluate_navigation(
        run_dir / name, "val", episodes=eval_episodes, seed=0, env_config=val_env_config()
    )
    previous = state["checkpoint"]
    state["evals"].append(
        {
            "env_steps": steps,
            **{m: float(report[m]) for m in METRICS},
            "wall_s": time.perf_counter() - start,
        }
    )
    state["env_steps"], state["checkpoint"] = steps, name
    write_json(run_dir / "state.json", state)
    if previous and previous != name:
        shutil.rmtree(run_dir / previous, ignore_errors=True)


def export_task(data_dir: Path) -> None:
    """The task's scenes in SAVN's offline format (frames only), once."""
    from dve_rllib.navigation.backends.miniworld.export import export_savn_offline

    wanted = [savn_name(s) for s in (*TRAIN_SCENES, *VAL_SCENES)]
    if all((data_dir / name / "images.hdf5").is_file() for name in wanted):
        return
    print(f"exporting {len(wanted)} MiniWorld scenes to {data_dir} ...", flush=True)
    export_savn_offline(
        {"backend": "miniworld", **FRAME}, [*TRAIN_SCENES, *VAL_SCENES], data_dir, features=None
    )


# ---------------------------------------------------------------- outputs


def plot(curves: Mapping[str, Any], labels: Mapping[str, str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 2, figsize=(10, 4))
    for axis, metric, title in zip(
        axes, ("success", "spl"), ("val success", "val SPL"), strict=True
    ):
        for method, curve in curves.items():
            x = [p["env_steps"] for p in curve]
            mean = [p[metric]["mean"] for p in curve]
            line = axis.plot(
                x,
                mean,
                marker="o",
                label=f"{labels.get(method, method)} ({curve[0]['seeds'] if curve else 0} seeds)",
            )[0]
            axis.fill_between(
                x,
                [p[metric]["min"] for p in curve],
                [p[metric]["max"] for p in curve],
                color=line.get_color(),
                alpha=0.2,
            )
        axis.set_xlabel("env steps per run")
        axis.set_ylabel(title)
        axis.set_title(f"{title}: mean over seeds, band min to max")
        axis.legend()
    figure.tight_layout()
    temporary = path.with_name(path.name + ".tmp.png")
    figure.savefig(temporary, dpi=100)
    plt.close(figure)
    os.replace(temporary, path)


def write_outputs(out: Path, states: list[dict], methods: Sequence[str], study: dict) -> str:
    from dve_rllib.tuned_examples.generate import NAVIGATION_VARIANTS

    labels = {m: NAVIGATION_VARIANTS[m][0] for m in methods}
    curves = aggregate(states, methods)
    round_, rows = final_rows(curves)
    plan = study["plan"]
    conditions = (
        f"{len(TRAIN_SCENES)} MiniWorld training kitchens, val kitchens "
        f"{', '.join(s.rsplit('_', 1)[1] for s in VAL_SCENES)}, targets {', '.join(TARGETS)}, "
        f"32x32 frames through savn_offline, {plan['eval_episodes']} val episodes per "
        f"evaluation, seeds {', '.join(map(str, plan['seeds']))}, "
        f"{used_seconds(states) / 3600:.2f} h of a {plan['hours']} h budget on {study['machine']}"
    )
    text = verdict(rows, labels, conditions)
    table = table_markdown(rows, labels, round_) if rows else "No finished round yet.\n"
    (out / "table.md").write_text(f"{table}\n{text}\n")
    write_json(
        out / "summary.json",
        {"curves": curves, "final_round": round_, "final": rows, "verdict": text, **study},
    )
    if any(curves.values()):
        plot(curves, labels, out / "curves.png")
    return f"{table}\n{text}"


# ---------------------------------------------------------------- main


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--out", type=Path, default=REPO / "benchmarks" / "out" / "navigation_study"
    )
    parser.add_argument("--hours", type=float, default=2.0, help="wall-clock budget (default 2)")
    parser.add_argument("--chunk", type=int, default=6000, help="env steps per run per round")
    parser.add_argument("--eval-episodes", type=int, default=60, help="val episodes per evaluation")
    parser.add_argument("--methods", nargs="+", default=list(DEFAULT_METHODS))
    parser.add_argument("--seeds", nargs="+", type=int, default=list(DEFAULT_SEEDS))
    parser.add_argument("--data-dir", type=Path, help="the export (default OUT/scenes)")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)

    from dve_rllib.tuned_examples.generate import NAVIGATION_VARIANTS

    unknown = [m for m in args.methods if m not in NAVIGATION_VARIANTS]
    if unknown or args.hours <= 0 or args.chunk < 1 or args.eval_episodes < 1:
        parser.error(
            f"--methods must be among {', '.join(NAVIGATION_VARIANTS)} (got {unknown})"
            if unknown
            else "--hours, --chunk and --eval-episodes must be positive"
        )
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    data_dir = (args.data_dir or out / "scenes").resolve()
    plan = {
        "methods": args.methods,
        "seeds": args.seeds,
        "chunk": args.chunk,
        "eval_episodes": args.eval_episodes,
        "hours": args.hours,
        "train_scenes": list(TRAIN_SCENES),
        "val_scenes": list(VAL_SCENES),
        "targets": list(TARGETS),
    }
    # The budget may change between resumes (to go on longer); nothing else may.
    check_plan(out, {k: v for k, v in plan.items() if k != "hours"})
    study = {"plan": plan, "machine": f"{platform.machine()}, {os.cpu_count()} CPUs"}
    write_json(
        out / "study.json", {**study, "plan": {k: v for k, v in plan.items() if k != "hours"}}
    )
    export_task(data_dir)
    states = load_states(out, args.methods, args.seeds)
    train_rounds(states, out, data_dir, args.chunk, args.eval_episodes, args.hours * 3600)
    print(write_outputs(out, states, args.methods, study))
    print(f"written: {out / 'table.md'}, {out / 'curves.png'}, {out / 'summary.json'}")
    return 0


def train_rounds(
    states: list[dict], out: Path, data_dir: Path, chunk: int, eval_episodes: int, budget_s: float
) -> None:
    """Chunks of the runs, round by round, on a local Ray head, while the next round fits."""
    import ray

    import dve_rllib
    from dve_rllib.local_ray.head import start_local_head

    # A kill (SIGTERM) ends the run through SystemExit and the finally below,
    # which stops the Ray head; the chunk in progress is lost and redone on
    # resume. Set before the head starts (start_local_head stops a head it was
    # interrupted in starting) and again after ray.init, whose core worker
    # installs a SIGTERM handler that aborts.
    def exit_on_sigterm(number, frame):
        sys.exit(128 + number)

    signal.signal(signal.SIGTERM, exit_on_sigterm)
    head = start_local_head(num_cpus=2)
    try:
        ray.init(address=head.address, log_to_driver=False)
        signal.signal(signal.SIGTERM, exit_on_sigterm)
        dve_rllib.register()
        while True:
            index, opens_round = next_run(states)
            if opens_round and not round_fits(states, budget_s):
                break
            state = states[index]
            run_dir = out / "runs" / run_name(state["method"], state["seed"])
            run_dir.mkdir(parents=True, exist_ok=True)
            target = (len(state["evals"]) + 1) * chunk
            train_chunk(state, data_dir, run_dir, target, eval_episodes)
            last = state["evals"][-1]
            print(
                f"{run_name(state['method'], state['seed'])}: {state['env_steps']} env steps, "
                f"val success {last['success']:.3f}, spl {last['spl']:.3f} "
                f"({used_seconds(states) / 60:.1f} min used)",
                flush=True,
            )
    finally:
        ray.shutdown()
        head.stop()


if __name__ == "__main__":
    sys.exit(main())
