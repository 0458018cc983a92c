"""Tune's state files of one experiment: a last good copy kept during the run, put back on resume.

`TuneStateBackup` copies each whole state file of an experiment directory to
`STATE_BACKUP_DIR` while the run goes on (`keep`) and, before `--resume`,
repairs the files a kill left empty or cut short (`recover`); docs/cli.md
("Resuming") says why and what a user sees.
"""

from __future__ import annotations

import glob
import io
import json
import os
import pickletools
import time

from dve_rllib.experiments.console import print_warning
from dve_rllib.experiments.errors import ExperimentError

#: Where, in the experiment directory, the last good copy of each state file is kept.
STATE_BACKUP_DIR = ".dve_last_good_state"
#: Tune's state files in the experiment directory: the trials
#: (experiment_state-<time>.json, JSON) and the search algorithm's
#: (basic-variant-state-<time>.json, a pickle despite its name).
STATE_FILE_PATTERNS = ("experiment_state-*.json", "*-state-*.json")
#: The Tuner's own state (a pickle); a resumed run rewrites it in place too.
TUNER_FILE = "tuner.pkl"


class TuneStateBackup:
    """The last good copy of Tune's state files in the experiment directory `path`.

    Local paths only: for a URI, or a directory that does not exist, `keep`
    and `recover` do nothing (left to Tune).
    """

    def __init__(self, path: str) -> None:
        self.path = path
        self.backup_dir = os.path.join(path, STATE_BACKUP_DIR)
        # (mtime, size) of each file as last copied.
        self._copied: dict[str, tuple[float, int]] = {}

    def _is_local(self) -> bool:
        return "://" not in self.path and os.path.isdir(self.path)

    def state_files(self) -> list[str]:
        """The names of Tune's state files in the experiment directory, sorted."""
        names = set()
        for pattern in STATE_FILE_PATTERNS:
            names.update(os.path.basename(f) for f in glob.glob(os.path.join(self.path, pattern)))
        return sorted(names)

    def _kept_files(self) -> list[str]:
        """The files `keep` keeps a whole copy of: Tune's state files and tuner.pkl."""
        tuner = [TUNER_FILE] if os.path.exists(os.path.join(self.path, TUNER_FILE)) else []
        return self.state_files() + tuner

    def keep(self) -> None:
        """Copies each state file that changed since its last copy and is whole.

        Each file is read once and checked whole before it is copied (Tune's
        syncer, a thread of this driver, may start a rewrite at any moment);
        the copy is only ever replaced by rename, so it is always the last
        good state.
        """
        if not self._is_local():
            return
        for name in self._kept_files():
            live = os.path.join(self.path, name)
            try:
                stat = os.stat(live)
                if self._copied.get(name) == (stat.st_mtime, stat.st_size):
                    continue
                with open(live, "rb") as stream:
                    data = stream.read()
            except OSError:
                continue
            if not _whole_data(name, data):
                continue
            os.makedirs(self.backup_dir, exist_ok=True)
            _write_atomically(data, os.path.join(self.backup_dir, name))
            self._copied[name] = (stat.st_mtime, stat.st_size)

    def recover(self, where: str) -> None:
        """Puts back the last good copy of each state file that a kill left broken.

        A tuner.pkl without any experiment_state file (a kill before Tune's
        first save) is an error. A state file or tuner.pkl that is empty or
        cut short is replaced by its kept copy (with a warning naming both);
        without one, a state file is moved aside when an older whole one of
        its kind remains (Tune then reads that one, as it reads the newest),
        and otherwise it is an error naming the file. `where` starts the
        messages.
        """
        if not self._is_local():
            return
        path = self.path
        tuner = os.path.join(path, TUNER_FILE)
        if os.path.exists(tuner) and not is_whole(tuner):
            if not self._restore_kept_copy(tuner):
                raise ExperimentError(
                    f"{where}: --resume: {tuner} is empty or cut short (a kill while it was "
                    "written) and no good copy of it was kept: nothing can be recovered; start "
                    f"the experiment again without --resume after removing {path}"
                )
        saved = [n for n in self.state_files() if n.startswith("experiment_state-")]
        if os.path.exists(tuner) and not saved:
            raise ExperimentError(
                f"{where}: --resume: {path} has Tune's tuner.pkl but no experiment_state-*.json "
                "(the run was killed before Tune first saved its trials): nothing can be "
                f"recovered; start the experiment again without --resume after removing {path}"
            )
        for name in self.state_files():
            live = os.path.join(path, name)
            if is_whole(live) or self._restore_kept_copy(live):
                continue
            # An older whole file of the same kind (a resumed run writes its own
            # experiment_state-<time>.json and basic-variant-state-<time>.json).
            kind = name[: name.index("state-") + len("state-")]
            others = [
                other
                for other in self.state_files()
                if other != name and other.startswith(kind) and is_whole(os.path.join(path, other))
            ]
            if others:
                os.replace(live, f"{live}.broken")
                print_warning(
                    f"--resume: {live} was empty or cut short and no good copy was kept; "
                    f"moved it to {live}.broken, Tune resumes from {others[-1]}"
                )
                continue
            raise ExperimentError(
                f"{where}: --resume: {live} is empty or cut short (the run was killed while Tune "
                "wrote it) and no good copy of it was kept: nothing can be recovered; start the "
                f"experiment again without --resume after removing {path}"
            )

    def _restore_kept_copy(self, live: str) -> bool:
        """Puts back the whole kept copy of `live` (with a warning); False if there is none."""
        good = os.path.join(self.backup_dir, os.path.basename(live))
        if not is_whole(good):
            return False
        with open(good, "rb") as stream:
            _write_atomically(stream.read(), live)
        when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(os.path.getmtime(good)))
        print_warning(
            f"--resume: {live} was empty or cut short (a kill while Tune wrote it); "
            f"restored the last good copy, saved {when}, from {good}"
        )
        return True


def is_whole(path: str) -> bool:
    """Whether a state file of Tune's (or tuner.pkl) is whole: JSON for the trials, else a pickle."""
    try:
        with open(path, "rb") as stream:
            data = stream.read()
    except OSError:
        return False
    return _whole_data(os.path.basename(path), data)


def _whole_data(name: str, data: bytes) -> bool:
    """Whether `data`, the content of Tune's state file `name`, is whole.

    A pickle is read opcode by opcode: nothing is unpickled.
    """
    if name.startswith("experiment_state-"):
        try:
            json.loads(data)
        except ValueError:
            return False
        return True
    try:
        for _ in pickletools.genops(io.BytesIO(data)):
            pass
    except Exception:  # noqa: BLE001 (any parse error: cut short or not a pickle)
        return False
    return True


def _write_atomically(data: bytes, target: str) -> None:
    """Writes `data` to `target` so that `target` is whole at every moment (rename)."""
    partial = f"{target}.partial"
    with open(partial, "wb") as stream:
        stream.write(data)
        stream.flush()
        os.fsync(stream.fileno())
    os.replace(partial, target)
