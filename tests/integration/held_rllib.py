"""The real `rllib` command with one more algorithm, HeldDVEPPO, for tests that kill a run.

HeldDVEPPO is DVEPPO whose trial, before it returns iteration
``DVE_TEST_HOLD_AT`` (or any later one), waits while the file
``DVE_TEST_HOLD_FILE`` exists (both read from this driver's environment,
at most ``HOLD_LIMIT_S`` seconds). A test that SIGKILLs the driver while the
trial is held can never race the run's end, on a fast machine as on a
loaded one; a run started without the file (the resumed one) is DVEPPO.
With ``DVE_TEST_HOLD_SAVE_FILE`` set, the trial also waits, while that file
exists, after each checkpoint is written to the trial directory and before
Tune hears of it (so Tune's state cannot record it yet). Each hold first
creates ``<file>.held`` (holding a checkpoint, its path), which a test
waits for: the kill then lands exactly there.

Run as ``python -m tests.integration.held_rllib ARGS`` (the ``rllib`` ARGS);
:func:`register` names HeldDVEPPO in a test's own process too, for the
``rllib`` commands that it runs in process (those refused before Ray trains).
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Mapping
from pathlib import Path

HOLD_LIMIT_S = 300.0


def register(environ: Mapping[str, str]) -> None:
    """Registers the project's names and HeldDVEPPO, its hold files and iteration read from `environ`.

    The class is made here, so Ray pickles it by value into the trial's process.
    """
    from ray.tune.registry import register_trainable

    import dve_rllib
    from dve_rllib.algorithms import DVEPPO

    hold_file = Path(environ["DVE_TEST_HOLD_FILE"])
    hold_at = int(environ["DVE_TEST_HOLD_AT"])
    save_file = environ.get("DVE_TEST_HOLD_SAVE_FILE")
    hold_save_file = Path(save_file) if save_file else None

    def hold(file: Path, what: str) -> None:
        if not file.exists():
            return
        file.with_name(f"{file.name}.held").write_text(what)
        deadline = time.monotonic() + HOLD_LIMIT_S
        while file.exists() and time.monotonic() < deadline:
            time.sleep(0.1)

    class HeldDVEPPO(DVEPPO):
        def step(self) -> dict:
            result = super().step()
            # `self.iteration` counts the iterations returned before this one.
            if self.iteration + 1 >= hold_at:
                hold(hold_file, f"iteration {self.iteration + 1}")
            return result

        def save(self, *args, **kwargs):
            # Trainable.save has persisted the checkpoint to the trial
            # directory; Tune records it when this returns.
            result = super().save(*args, **kwargs)
            if hold_save_file is not None:
                hold(hold_save_file, result.checkpoint.path)
            return result

    dve_rllib.register()
    register_trainable("HeldDVEPPO", HeldDVEPPO)


def main() -> int:
    from dve_rllib.cli.main import main as rllib

    register(os.environ)
    return rllib(sys.argv[1:])


if __name__ == "__main__":
    sys.exit(main())
