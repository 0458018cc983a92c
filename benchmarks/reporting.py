"""What the benchmark scripts write: the machine and commit of a report, its JSON file, and the
tables they print (the ProcGen roofline, the navigation roofline, the throughput summary)."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import tempfile
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
CPU_FLAGS = ("avx2", "avx512f", "avx512_vnni", "avx512_bf16", "amx_tile", "amx_bf16", "amx_int8")


def machine_info() -> dict[str, Any]:
    # torch and dve_rllib are imported where used: --help answers without loading them.
    import torch

    from dve_rllib.models.precision import cpu_bfloat16_flags

    try:
        cpuinfo = Path("/proc/cpuinfo").read_text()
    except OSError:
        cpuinfo = ""
    flags: set[str] = set()
    model = None
    for line in cpuinfo.splitlines():
        if line.startswith("flags") and not flags:
            flags = set(line.split(":", 1)[1].split())
        elif line.startswith("model name") and model is None:
            model = line.split(":", 1)[1].strip()
    try:
        capability = torch.backends.cpu.get_cpu_capability()
    except AttributeError:
        capability = None
    return {
        "cpus": os.cpu_count(),
        "cpu_model": model,
        "cpu_flags": {flag: flag in flags for flag in CPU_FLAGS},
        "native_bfloat16": bool(cpu_bfloat16_flags(cpuinfo)),
        "torch_cpu_capability": capability,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "mkldnn": torch.backends.mkldnn.is_available(),
    }


def git_info() -> dict[str, Any]:
    def git(*args: str) -> str | None:
        try:
            return subprocess.run(
                ["git", *args], cwd=REPO, capture_output=True, text=True, check=True
            ).stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            return None

    status = git("status", "--porcelain", "--untracked-files=no")
    return {
        "git_commit": git("rev-parse", "HEAD"),
        "git_dirty": None if status is None else bool(status),
    }


def write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=2)
            f.write("\n")
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def write_report(path: Path, report: dict[str, Any], summary) -> dict[str, Any]:
    """``report`` with the machine and the commit, written to ``path``; prints ``summary(report)``."""
    report = {**report, "machine": machine_info(), **git_info()}
    write_json_atomic(path, report)
    print()
    print(summary(report))
    print(f"written: {path}")
    return report


# --- the ProcGen roofline -----------------------------------------------------------


def format_roofline_table(report: dict[str, Any]) -> str:
    s, p = report["setting"], report["phases_median_s"]
    value_head = s["model_config"].get("dve_value_head")
    lines = [
        f"roofline: F = {s['envs']} envs x {s['steps']} steps = {s['frames']} frames, "
        f"{s['epochs']} epoch(s) x {s['minibatches']} minibatches of {s['minibatch_frames']}, "
        f"seq_len {s['seq_len']}, dtype {s['dtype']}, {s['threads']} threads, "
        f"value_head {value_head}"
        + (f" (N_b {s['model_config'].get('dve_num_heads')})" if value_head == "dve" else "")
        + (", channels_last" if s["channels_last"] else ""),
        "",
        f"{'phase':<34}{'median s':>10}",
    ]
    for key in (
        "rollout_inference_s",
        "rollout_inference_with_values_s",
        "value_pass_s",
        "learner_s",
    ):
        lines.append(f"{key:<34}{p[key]:>10.3f}")
    lines += ["", f"{'value pass chunk (frames)':<34}{'s':>10}"]
    for c, t in report["value_pass_chunked_s"].items():
        mark = "  <- best" if int(c) == report["value_pass_best_chunk_frames"] else ""
        lines.append(f"{c:<34}{t:>10.3f}{mark}")
    lines += [
        "",
        f"{'bound (env steps/s)':<34}{'':>10}",
        f"{'with values from the rollout':<34}{report['bound_with_rollout_values']:>10.1f}",
        f"{'with a separate value pass':<34}{report['bound_with_value_pass']:>10.1f}",
        f"{'with the best chunked value pass':<34}{report['bound_with_best_chunked_value_pass']:>10.1f}",
    ]
    cont = report.get("contention") or {}
    if cont.get("cpu_per_wall") is not None:
        lines.append(
            f"cpu/wall {cont['cpu_per_wall']:.2f} (threads {s['threads']}), load average "
            f"{cont['loadavg_1min_before']:.2f} -> {cont['loadavg_1min_after']:.2f}"
        )
    lines += _compile_lines(report.get("compile"), p["learner_s"])
    return "\n".join(lines)


def _compile_lines(comp: dict[str, Any] | None, eager_learner_s: float) -> list[str]:
    if comp is None:
        return []
    if not comp["ok"]:
        return ["", f"torch.compile learner failed: {comp['error'][:300]}"]
    return [
        "",
        f"torch.compile learner: compile {comp['compile_s']:.1f} s, steady "
        f"{comp['learner_s']:.3f} s vs eager {eager_learner_s:.3f} s "
        f"(x{comp['speedup_vs_eager']:.2f}); bounds {comp['bound_with_rollout_values']:.1f} "
        f"/ {comp['bound_with_value_pass']:.1f} env steps/s",
    ]


# --- the navigation roofline --------------------------------------------------------


def format_navigation_table(report: dict[str, Any]) -> str:
    """One path's plain-torch bound (a ``measure_navigation_bound`` report)."""
    s = report["setting"]
    lines = [
        f"navigation roofline ({report['navigation']}): visual {tuple(s['visual']['shape'])} "
        f"{s['visual']['dtype']}, LSTM {s['model_config_resolved']['lstm_cell_size']}, "
        f"{s['num_parameters']:,} parameters; rollout {s['envs']} envs x {s['steps']} steps, "
        f"learner {s['rows']} sequences x {s['seq_len']} steps, {s['threads']} threads",
        "",
        f"{'phase':<28}{'median s':>10}{'ms / env step':>16}",
        f"{'rollout':<28}{report['phases_median_s']['rollout_s']:>10.3f}"
        f"{1e3 * report['rollout_per_env_step_s']:>16.2f}",
        f"{'learner update':<28}{report['phases_median_s']['learner_s']:>10.3f}"
        f"{1e3 * report['learner_per_env_step_s']:>16.2f}",
        "",
        f"{'bound (env steps/s)':<28}{report['bound_env_steps_per_s']:>10.1f}",
    ]
    return "\n".join(lines)


#: Columns of the navigation summary table (tests/benchmarks check them).
NAVIGATION_COLUMNS = (
    "path",
    "rollout ms",
    "learner ms",
    "env ms",
    "model bound",
    "env alone",
    "bound",
    "training",
    "of bound",
    "of min(env, model)",
)
_NAVIGATION_WIDTHS = (14, 11, 11, 8, 13, 11, 8, 10, 10, 20)


def _navigation_row(cells) -> str:
    return "".join(
        f"{c:>{w}}" if i else f"{c:<{w}}"
        for i, (c, w) in enumerate(zip(cells, _NAVIGATION_WIDTHS, strict=True))
    )


def format_navigation_summary(report: dict[str, Any]) -> str:
    """The paths' bounds next to their training (a ``run_navigation`` report)."""
    lines = [
        "navigation roofline: ms per env step (medians), env steps/s; bound = 1 / (rollout + "
        "learner + env), training = DVEIMPALA on the same path and shapes",
        _navigation_row(NAVIGATION_COLUMNS),
    ]
    for path, e in report["paths"].items():
        training = e.get("training_env_steps_per_s")
        cells = [
            path,
            f"{e['rollout_ms_per_step']:.2f}",
            f"{e['learner_ms_per_step']:.2f}",
            f"{e['env_ms_per_step']:.2f}",
            f"{e['model_bound']:.1f}",
            f"{e['env_alone']:.1f}",
            f"{e['bound']:.1f}",
            "-" if training is None else f"{training:.1f}",
            "-" if training is None else f"{100 * e['fraction_of_bound']:.0f}%",
            "-" if training is None else f"{100 * e['fraction_of_min_env_model']:.0f}%",
        ]
        lines.append(_navigation_row(cells))
    for path, e in report["paths"].items():
        runs = e.get("training") or []
        for key in sorted(k for k in e if k.startswith("training_") and k.endswith("_per_s")):
            name = key[: -len("_env_steps_per_s")]
            if name == "training":
                continue
            lines.append(
                f"{path}: {name[len('training_') :]} (against {runs[0]['label']}): "
                f"{e[key]:.1f} env steps/s, x{e[name + '_ratio_same_round']:.2f} same round"
            )
    return "\n".join(lines)


# --- throughput ---------------------------------------------------------------------


def format_throughput_summary(report: dict[str, Any]) -> str:
    """The variants' speeds, fractions of the bound, phases and same-round ratios."""
    results = report["results"]
    lines = ["variant             median s/iter   env steps/s   of bound"]
    for r in results:
        fraction = r.get("fraction_of_bound")
        lines.append(
            f"{r['variant']:<19} {r['median_iteration_seconds']:>13.2f} "
            f"{r['env_steps_per_second']:>13.1f}   "
            + (f"{100 * fraction:5.1f}%" if fraction is not None else "  -")
        )
    lines += ["", "phases (median s per iteration):"]
    for r in results:
        phases = ", ".join(f"{k[:-2]} {v:.2f}" for k, v in r["phases_median_s"].items())
        lines.append(f"  {r['variant']}: {phases}")
    if "dve_overhead" in report:
        lines.append(f"DVE overhead vs scalar critic: {100 * report['dve_overhead']:+.1f}%")
    if "rollout_values_speedup" in report:
        lines.append(
            f"values from the rollout / value pass: {report['rollout_values_speedup']:.2f}x"
        )
    if "scalar_over_stock_speed" in report:
        lines.append(
            f"IMPALA CNN-LSTM speed / stock model speed: {report['scalar_over_stock_speed']:.2f}"
        )
    lines.append(
        f"cnn_compute_dtype 'auto' on this CPU: {report['machine']['cnn_compute_dtype_auto']}"
    )
    return "\n".join(lines)
