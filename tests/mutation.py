"""Mutation check of the method: each named fault must make the tests that guard it fail.

    python -m tests.mutation            # every fault (a few minutes)
    python -m tests.mutation --list     # the faults and the tests that should kill them
    python -m tests.mutation --only cc_not_added k1_k2_swapped

For each fault the package (``dve_rllib/``, ``tests/``, ``pyproject.toml``) is
copied to a temporary directory, one edit is applied there (an exact source
text replaced, found exactly once: a fault list that no longer matches the
code is an error, not a pass) and the fault's tests run there with
``PYTHONPATH`` at the copy. A fault is *killed* when a test fails (pytest exit
status 1); a collection error, a usage error (a test id that no longer exists)
or a timeout counts as an error. First the named tests run once on an
unchanged copy: a kill means nothing if the tests fail anyway. Exit status 1
if any fault survived or errored.

Not part of pytest (it runs pytest itself); the tests it names are part of the
normal suite. docs/model.md, "Mutation check", says when to run it.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
COPIED = ("dve_rllib", "tests", "pyproject.toml")
DEFAULT_TIMEOUT_S = 300


@dataclass(frozen=True)
class Fault:
    name: str
    file: str  # relative to the repository root
    old: str  # exact source text, found exactly once
    new: str
    tests: tuple[str, ...]  # pytest node ids that must fail
    what: str


LEARNERS = "tests/algorithms/test_dve_learners.py"
LOSSES = "tests/test_losses.py"
HEADS = "tests/models/test_value_heads.py"
PPO2 = "tests/algorithms/test_ppo2_learner.py"
REWARDS = "tests/connectors/test_reward_normalization.py"
SCHEDULE = "tests/algorithms/test_cc_schedule.py"
NAV_ENV = "tests/navigation/test_navigation_env.py"
NAV_TASK = "tests/navigation/test_navigation_task.py"
SAVN_MATHS = "tests/navigation/savn/test_adaptation.py"
SAVN_MODULE = "tests/navigation/savn/test_module.py"
NAV_MODEL = "tests/navigation/test_navigation_module.py"
PADDING = "tests/connectors/test_observation_padding.py"

_IMPALA_LEARNER = "class DVEIMPALATorchLearner(PhaseTimersMixin, CCLossMixin, IMPALATorchLearner):"

FAULTS: tuple[Fault, ...] = (
    Fault(
        "cc_not_added",
        "dve_rllib/algorithms/cc_loss.py",
        "total_loss = total_loss + cc_loss",
        "total_loss = total_loss",
        (
            f"{LEARNERS}::test_the_learner_adds_l_cc_only_when_the_pushed_state_says_so",
            f"{LEARNERS}::test_l_cc_on_changes_the_gradient_by_exactly_the_gradient_of_l_cc",
        ),
        "L_CC is computed and logged but not added to the loss",
    ),
    Fault(
        "cc_detached",
        "dve_rllib/algorithms/cc_loss.py",
        "total_loss = total_loss + cc_loss",
        "total_loss = total_loss + cc_loss.detach()",
        (f"{LEARNERS}::test_l_cc_on_changes_the_gradient_by_exactly_the_gradient_of_l_cc",),
        "L_CC added as a constant: the loss value moves, the gradient does not",
    ),
    Fault(
        "cc_added_when_off",
        "dve_rllib/algorithms/cc_loss.py",
        "if self._cc_active:",
        "if True:",
        (
            f"{LEARNERS}::test_the_learner_adds_l_cc_only_when_the_pushed_state_says_so",
            f"{LEARNERS}::test_l_cc_on_changes_the_gradient_by_exactly_the_gradient_of_l_cc",
        ),
        "L_CC added whatever the schedule says",
    ),
    Fault(
        "k1_k2_swapped",
        "dve_rllib/losses.py",
        "return k1 * confusion_term + k2 * contribution_term",
        "return k2 * confusion_term + k1 * contribution_term",
        (f"{LOSSES}::test_cc_loss_hand_values",),
        "k1 weighs the contribution term and k2 the confusion term",
    ),
    Fault(
        "attention_wrong_axis",
        "dve_rllib/models/value_heads.py",
        "alpha = torch.softmax(self.alpha_logits(alpha_features), dim=-1)",
        "alpha = torch.softmax(self.alpha_logits(alpha_features), dim=0)",
        (
            f"{HEADS}::test_value_is_attention_weighted_sum_of_hypotheses",
            f"{HEADS}::test_gradients_reach_alpha_and_mu",
        ),
        "softmax over the batch axis instead of the N_b heads",
    ),
    Fault(
        "value_not_sum_alpha_mu",
        "dve_rllib/models/value_heads.py",
        "return (alpha * mu).sum(dim=-1), alpha, mu",
        "return mu.mean(dim=-1), alpha, mu",
        (f"{HEADS}::test_value_is_attention_weighted_sum_of_hypotheses",),
        "V is the plain mean of the hypotheses, not sum_i alpha_i mu_i",
    ),
    Fault(
        "ppo2_clip_ignores_v_old",
        "dve_rllib/ppo_losses.py",
        "clipped = old_values + (values - old_values).clamp(-clip, clip)",
        "clipped = values.clamp(-clip, clip)",
        (
            "tests/test_ppo_losses.py::test_ppo2_takes_the_worse_of_the_plain_and_the_clipped_value",
            f"{PPO2}::test_ppo2_clipping_acts_only_when_the_value_moved_from_v_old",
        ),
        "ppo2's value clip around 0 instead of around V_old",
    ),
    Fault(
        "ppo2_learner_v_old_is_v",
        "dve_rllib/algorithms/ppo2_learner.py",
        "old_values=batch.get(Columns.VF_PREDS),",
        "old_values=values.detach(),",
        (f"{PPO2}::test_ppo2_clipping_acts_only_when_the_value_moved_from_v_old",),
        "the learner passes the current V as V_old: the clip never acts",
    ),
    Fault(
        "raw_rewards_trained_on",
        "dve_rllib/connectors/reward_normalization.py",
        'buffer.data = np.asarray(lookback + record["rewards"], dtype=np.float32)',
        "buffer.data = np.asarray(buffer.data, dtype=np.float32)",
        (
            f"{REWARDS}::test_the_learner_trains_on_the_recorded_rewards",
            f"{PPO2}::test_the_pipeline_keeps_v_old_and_uses_normalised_rewards_only_when_asked",
        ),
        "rewards normalised on the env runners, the raw ones written back for the learner",
    ),
    Fault(
        "normalized_rewards_not_used",
        "dve_rllib/algorithms/ppo2_learner.py",
        "pipeline.prepend(UseNormalizedRewards())",
        "pass",
        (f"{PPO2}::test_the_pipeline_keeps_v_old_and_uses_normalised_rewards_only_when_asked",),
        "the learner's pipeline lacks UseNormalizedRewards: it trains on raw rewards",
    ),
    Fault(
        "schedule_switch_step_lost",
        "dve_rllib/algorithms/cc_schedule.py",
        'self.switch_env_step = state["switch_env_step"]',
        "pass",
        (f"{SCHEDULE}::test_restored_switch_stays_on_and_keeps_its_step",),
        "a restored schedule is on but forgets the env step it switched at",
    ),
    Fault(
        "impala_cc_missing",
        "dve_rllib/algorithms/dve_learners.py",
        _IMPALA_LEARNER,
        _IMPALA_LEARNER.replace("CCLossMixin, ", ""),
        (
            f"{LEARNERS}::test_impala_learner_adds_l_cc_to_the_v_trace_loss_when_on",
            f"{LEARNERS}::test_impala_l_cc_changes_the_gradient",
        ),
        "DVEIMPALA's learner is IMPALA's without the L_CC mixin",
    ),
    Fault(
        "partitions_overlap",
        "dve_rllib/navigation/env.py",
        "return scenes[bounds[part] : bounds[part + 1]]",
        "return scenes[bounds[part] : bounds[part + 1] + 1]",
        (f"{NAV_ENV}::test_partition_mode_gives_disjoint_scene_sets",),
        "each env runner's scene slice takes its neighbour's first scene too",
    ),
    Fault(
        "runners_share_a_slot",
        "dve_rllib/navigation/env.py",
        "return min(max(int(worker_index) - 1, 0), slots - 1), slots",
        "return 0, slots",
        (f"{NAV_ENV}::test_partition_mode_gives_disjoint_scene_sets",),
        "every env runner gets the first partition",
    ),
    Fault(
        "spl_path_in_edges",
        "dve_rllib/navigation/lattice.py",
        "frontier = deque([(start, 1)])",
        "frontier = deque([(start, 0)])",
        (
            f"{NAV_ENV}::test_spaces_and_first_observation",
            f"{NAV_ENV}::test_optimal_path_succeeds_with_spl_one",
        ),
        "the shortest path length L counts edges, not nodes (SAVN counts the Done step)",
    ),
    Fault(
        "spl_formula_in_edges",
        "dve_rllib/navigation/metrics.py",
        "return float(shortest_path_length) / float(max(path_length, shortest_path_length))",
        "return float(shortest_path_length - 1) / float(max(path_length, shortest_path_length))",
        (f"{NAV_TASK}::test_spl_by_hand",),
        "SPL takes L - 1 (the moves, without Done) over the episode length",
    ),
    Fault(
        "savn_inner_step_ascends",
        "dve_rllib/navigation/savn/adaptation.py",
        "name: p if g is None else p - lr * g",
        "name: p if g is None else p + lr * g",
        (f"{SAVN_MATHS}::test_two_inner_steps_by_hand",),
        "SAVN's inner step climbs the learned loss instead of descending it",
    ),
    Fault(
        "savn_meta_gradient_cut",
        "dve_rllib/navigation/savn/module.py",
        "params = self.inner_step(params, latent[0], logits[0], create_graph=meta_gradient)",
        "params = self.inner_step(params, latent[0], logits[0], create_graph=False)",
        (f"{SAVN_MODULE}::test_one_update_moves_the_learned_loss_and_the_initial_weights",),
        "the learner's replay takes the inner steps without their graph: no meta-gradient",
    ),
    Fault(
        "savn_runner_does_not_adapt",
        "dve_rllib/navigation/savn/adaptation.py",
        "self.params = {n: p.detach().requires_grad_() for n, p in params.items()}",
        "self.params = {n: p.detach().requires_grad_() for n, p in self.params.items()}",
        (
            f"{SAVN_MODULE}::test_learner_replay_rebuilds_the_env_runners_logits_and_adaptation_changes_them",
        ),
        "the env runners keep acting with the episode's first weights after an inner step",
    ),
    Fault(
        "nav_loop_steps_padding",
        "dve_rllib/navigation/module.py",
        "            n = int(active[t])\n",
        "            n = batch_size\n",
        (f"{NAV_MODEL}::test_the_recurrent_loop_steps_only_the_rows_inside_their_sequence",),
        "the navigation LSTM steps every row at every step, padding included",
    ),
    Fault(
        "padding_put_back_shifted",
        "dve_rllib/connectors/observation_padding.py",
        "full[valid] = values[index[valid] - 1]",
        "full[valid] = values[np.maximum(index[valid] - 2, 0)]",
        (f"{PADDING}::test_set_aside_observations_give_rllibs_padded_batch",),
        "the observations put back after batching land one step late",
    ),
)


def copy_package(dest: Path) -> None:
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", ".pytest_cache")
    for name in COPIED:
        source = ROOT / name
        if source.is_dir():
            shutil.copytree(source, dest / name, ignore=ignore)
        else:
            shutil.copy2(source, dest / name)


def source_of(fault: Fault, root: Path) -> str:
    """The fault's file under ``root``; exits naming the fault unless its text is there once."""
    path = root / fault.file
    text = path.read_text() if path.is_file() else ""
    count = text.count(fault.old)
    if count != 1:
        # A stale fault list must not pass silently.
        raise SystemExit(
            f"fault {fault.name}: the text to replace occurs {count} times in {fault.file} "
            "(expected exactly once); update tests/mutation.py"
        )
    return text


def apply(fault: Fault, root: Path) -> None:
    text = source_of(fault, root)
    (root / fault.file).write_text(text.replace(fault.old, fault.new))


def run_tests(root: Path, tests: tuple[str, ...], timeout_s: float) -> tuple[str, list[str], float]:
    """(outcome, failing test ids, seconds): outcome "pass", "fail", "error" or "timeout"."""
    env = dict(os.environ, PYTHONPATH=str(root), PYTHONDONTWRITEBYTECODE="1")
    command = [sys.executable, "-m", "pytest", "-q", "-rfE", "-p", "no:cacheprovider", *tests]
    start = time.monotonic()
    try:
        completed = subprocess.run(
            command, cwd=root, env=env, capture_output=True, text=True, timeout=timeout_s
        )
    except subprocess.TimeoutExpired:
        return "timeout", [], time.monotonic() - start
    seconds = time.monotonic() - start
    output = completed.stdout + completed.stderr
    failing = re.findall(r"^(?:FAILED|ERROR) (\S+)", output, flags=re.MULTILINE)
    outcome = {0: "pass", 1: "fail"}.get(completed.returncode, "error")
    if outcome == "error":
        failing = failing or [output.strip().splitlines()[-1] if output.strip() else "no output"]
    return outcome, failing, seconds


def check_imports_from(root: Path) -> None:
    """The copy, not the installed package, is what the tests import."""
    env = dict(os.environ, PYTHONPATH=str(root))
    where = subprocess.run(
        [sys.executable, "-c", "import dve_rllib; print(dve_rllib.__file__)"],
        cwd=root,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    ).stdout.strip()
    if not Path(where).resolve().is_relative_to(root.resolve()):
        raise SystemExit(f"the copy at {root} imports dve_rllib from {where}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m tests.mutation", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--list", action="store_true", help="print the faults and their tests")
    parser.add_argument("--only", nargs="+", metavar="NAME", help="run only these faults")
    parser.add_argument(
        "--timeout", type=float, default=DEFAULT_TIMEOUT_S, help="seconds per fault"
    )
    args = parser.parse_args(argv)

    faults = list(FAULTS)
    if args.only:
        known = {f.name for f in FAULTS}
        unknown = [name for name in args.only if name not in known]
        if unknown:
            parser.error(
                f"unknown fault(s) {', '.join(unknown)}; allowed: {', '.join(sorted(known))}"
            )
        faults = [f for f in FAULTS if f.name in args.only]
    if args.list:
        for fault in faults:
            print(f"{fault.name}  ({fault.file}): {fault.what}")
            for test in fault.tests:
                print(f"    {test}")
        return 0

    total_start = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="dve_mutation_") as tmp:
        pristine = Path(tmp) / "pristine"
        copy_package(pristine)
        for fault in faults:  # every fault's text is there before anything runs
            source_of(fault, pristine)
        check_imports_from(pristine)
        tests = tuple(dict.fromkeys(t for f in faults for t in f.tests))
        outcome, failing, seconds = run_tests(pristine, tests, args.timeout * 2)
        if outcome != "pass":
            print(f"baseline: the named tests do not pass on the unchanged code ({outcome}):")
            for line in failing:
                print(f"    {line}")
            return 1
        print(f"baseline: {len(tests)} tests pass on the unchanged code ({seconds:.0f} s)")

        rows = []
        for fault in faults:
            copy = Path(tmp) / fault.name
            shutil.copytree(pristine, copy)
            apply(fault, copy)
            outcome, failing, seconds = run_tests(copy, fault.tests, args.timeout)
            status = {"fail": "killed", "pass": "SURVIVED"}.get(outcome, outcome.upper())
            killers = ", ".join(t.split("::")[-1] for t in failing) if failing else "-"
            rows.append((fault.name, status, killers, seconds))
            print(f"  {fault.name}: {status} ({seconds:.1f} s)", flush=True)
            shutil.rmtree(copy, ignore_errors=True)

    width = max(len(r[0]) for r in rows)
    print()
    print(f"{'fault':<{width}}  {'result':<8}  {'seconds':>7}  killed by")
    for name, status, killers, seconds in rows:
        print(f"{name:<{width}}  {status:<8}  {seconds:7.1f}  {killers}")
    bad = [r[0] for r in rows if r[1] != "killed"]
    total = time.monotonic() - total_start
    print(f"\n{len(rows) - len(bad)}/{len(rows)} faults killed in {total:.0f} s")
    if bad:
        print(f"not killed: {', '.join(bad)}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
