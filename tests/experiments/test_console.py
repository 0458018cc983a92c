"""What a run prints and keeps quiet: no colour codes where nobody sees them, log filters."""

from __future__ import annotations

import io
import logging
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from dve_rllib.experiments import console as output


def test_no_colour_codes_on_a_stream_that_is_not_a_terminal(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    stream = io.StringIO()
    monkeypatch.setattr(sys, "stdout", stream)
    monkeypatch.setattr(sys, "stderr", io.StringIO())
    monkeypatch.delenv("RAY_COLOR_PREFIX", raising=False)
    output.plain_output()
    output.plain_output()  # twice wraps once
    print("\x1b[36m(DVEPPO pid=1)\x1b[0m hello \x1b[32m[repeated 2x]\x1b[0m")
    assert stream.getvalue() == "(DVEPPO pid=1) hello [repeated 2x]\n"
    import os

    assert os.environ["RAY_COLOR_PREFIX"] == "0"


def test_log_handlers_set_up_before_it_lose_their_colour_codes_too(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Ray's and Tune's handlers hold the stderr of their import, e.g. for the
    # message about a failed trial.
    stream = io.StringIO()
    monkeypatch.setattr(sys, "stdout", io.StringIO())
    monkeypatch.setattr(sys, "stderr", stream)
    logger = logging.getLogger("dve_rllib.test_colour")
    handler = logging.StreamHandler(stream)
    logger.addHandler(handler)
    try:
        output.plain_output()
        logger.error("\x1b[31mTrial PPO_1 errored\x1b[0m")
    finally:
        logger.removeHandler(handler)
    assert stream.getvalue() == "Trial PPO_1 errored\n"


def test_quiet_logs_drops_only_the_listed_messages(caplog: pytest.LogCaptureFixture) -> None:
    logger = logging.getLogger("dve_rllib.test_quiet")
    output.quiet_logs([("dve_rllib.test_quiet", "You are running ")])
    with caplog.at_level(logging.INFO, logger="dve_rllib.test_quiet"):
        logger.warning("You are running DVEPPO on the new API stack! ...")
        logger.warning("Something that matters")
    assert [r.getMessage() for r in caplog.records] == ["Something that matters"]


def test_the_worker_hook_runs_without_dve_rllib(tmp_path: Path) -> None:
    # Ray pickles the hook for workers that may not have dve_rllib installed.
    from ray import cloudpickle

    hook = tmp_path / "hook.pkl"
    hook.write_bytes(cloudpickle.dumps(output.worker_setup_hook([("w", "noise")])))
    code = textwrap.dedent(
        f"""
        import logging, pickle, sys
        sys.modules["dve_rllib"] = None  # importing dve_rllib now fails
        pickle.loads(open({str(hook)!r}, "rb").read())()
        logging.basicConfig(format="%(message)s")
        logging.getLogger("w").warning("noise from RLlib")
        logging.getLogger("w").warning("kept")
        """
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stderr.splitlines() == ["kept"]


def test_the_quiet_rules_name_real_ray_loggers() -> None:
    # A rule for a logger Ray no longer has would silently stop working.
    import importlib

    for name, _ in output.QUIET_LOGS:
        module = importlib.import_module(name)
        assert getattr(module, "logger", None) is logging.getLogger(name), name
