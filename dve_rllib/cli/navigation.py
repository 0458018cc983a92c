"""``rllib navigation``: MiniWorld scenes in SAVN's format, their timing, SAVN's agents."""

from __future__ import annotations

import argparse
import contextlib
import sys
import time
from pathlib import Path

from dve_rllib.cli import common
from dve_rllib.experiments import console as output
from dve_rllib.experiments.files import parse_json_option

# MiniWorld's backend and SAVN's weights (torch) are imported by the commands that use them,
# so that building the parser stays fast.

DESCRIPTION = """\
``rllib navigation export-miniworld|time-miniworld|import-savn-weights``: SAVN's task from a shell.

``export-miniworld --out DIR --scenes ...`` writes MiniWorld scenes in SAVN's
offline format (``dve_rllib.navigation.backends.miniworld.export``), so that
the "savn_offline" backend, or SAVN's own code, reads them as it reads
SAVN's data. ``time-miniworld`` times building one scene and rendering
all its frames. ``import-savn-weights WEIGHTS --out DIR`` writes SAVN's
published agents as checkpoints that ``rllib evaluate`` reads
(``dve_rllib.experiments.savn_checkpoint``). The parser imports neither Ray nor
MiniWorld.
"""

EXPORT_DESCRIPTION = """\
Write MiniWorld scenes in SAVN's offline format, one folder per scene under
--out DIR: graph.json, grid.json, visible_object_map.json, images.hdf5 (the RGB
frame of every state) and, unless --no-features, resnet18_featuremap.hdf5
(a fixed random projection of each frame, NOT ResNet-18: the file name is
SAVN's so that its readers find it). The folders get SAVN's scene names
(miniworld_kitchen_7 -> FloorPlan7_physics), so that backend "savn_offline"
with data_dir DIR reads them with SAVN's splits; --miniworld-names keeps
the MiniWorld names. Prints each folder written.
"""

EXPORT_EPILOG = """\
examples:
  rllib navigation export-miniworld --out data/miniworld_offline --scenes miniworld_kitchen_1
  rllib navigation export-miniworld --scenes split:val split:test --out DIR \\
      --frame-width 96 --frame-height 96
"""

IMPORT_DESCRIPTION = """\
Write one of SAVN's published agents (allenai/savn's pretrained_models.tar.gz:
nonadaptivea3c_pretrained.dat, savn_pretrained.dat) as a checkpoint directory
that `rllib evaluate --split test` and `rllib analyze navigation-select` read.
SAVN's BaseModel (the non-adaptive A3C) becomes a DVEIMPALA agent with the
settings of the tuned example ai2thor_a3c, SAVN a SAVN agent with those of
ai2thor_savn (the file's kind is told by its keys). The file is read with
torch.load(weights_only=True): no code in it runs. Every key must land, and
every module parameter be filled, with SAVN's shapes; the keys SAVN's forward
never reads are dropped and listed. --data-dir is SAVN's data/thor_offline_data
(the env on it gives the module its input shapes; evaluate plays on it). The
checkpoint holds the agent and its config, no training state: it evaluates,
it does not resume. It is signed with this machine's checkpoint key.
"""

IMPORT_EPILOG = """\
examples (in allenai/savn's folder, after its README's tar -xzf steps):
  rllib navigation import-savn-weights pretrained_models/savn_pretrained.dat --out ckpt/savn
  rllib navigation import-savn-weights pretrained_models/nonadaptivea3c_pretrained.dat \\
      --out ckpt/a3c --data-dir data/thor_offline_data
  rllib evaluate ckpt/savn --split test --out savn_test.json
"""


def add_parser(commands: argparse._SubParsersAction) -> None:
    """Adds ``rllib navigation export-miniworld``, ``time-miniworld`` and ``import-savn-weights``."""
    navigation = commands.add_parser(
        "navigation",
        help="SAVN's navigation task: rllib navigation "
        "export-miniworld|time-miniworld|import-savn-weights",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    actions = navigation.add_subparsers(dest="action", metavar="ACTION", required=True)
    export = actions.add_parser(
        "export-miniworld",
        help="write MiniWorld scenes in SAVN's offline format",
        description=EXPORT_DESCRIPTION,
        epilog=EXPORT_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    # --out, as in the other rllib commands that write (rllib example get, results).
    export.add_argument(
        "--out",
        type=Path,
        required=True,
        metavar="DIR",
        help="output folder (one subfolder per scene; created if missing)",
    )
    export.add_argument(
        "--scenes",
        nargs="+",
        required=True,
        metavar="SCENE",
        help="scene names (miniworld_<room_type>_<id>) or split:<split>[:<room_type>]",
    )
    _frame_size_arguments(export)
    export.add_argument("--no-features", action="store_true", help="write images.hdf5 only")
    export.add_argument(
        "--miniworld-names",
        action="store_true",
        help="keep the MiniWorld scene names (default: SAVN's, for the savn_offline backend)",
    )
    export.set_defaults(func=export_miniworld)
    timing = actions.add_parser(
        "time-miniworld",
        help="time building one MiniWorld scene and rendering its frames",
        description="Build one MiniWorld scene, render every state's frame, print the times.",
    )
    timing.add_argument(
        "--scene",
        default="miniworld_kitchen_1",
        metavar="SCENE",
        help="a scene name (default %(default)s)",
    )
    _frame_size_arguments(timing)
    timing.set_defaults(func=time_miniworld)
    savn = actions.add_parser(
        "import-savn-weights",
        help="write SAVN's pretrained agents as checkpoints rllib evaluate reads",
        description=IMPORT_DESCRIPTION,
        epilog=IMPORT_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    savn.add_argument(
        "weights",
        type=Path,
        metavar="WEIGHTS",
        help="savn_pretrained.dat or nonadaptivea3c_pretrained.dat",
    )
    savn.add_argument(
        "--out",
        type=Path,
        required=True,
        metavar="DIR",
        help="the checkpoint directory (new or empty)",
    )
    savn.add_argument(
        "--data-dir",
        type=Path,
        default=Path("data/thor_offline_data"),  # savn_import.DEFAULT_DATA_DIR, not imported
        metavar="DIR",
        help="SAVN's offline data (default %(default)s, as SAVN's README unpacks it)",
    )
    savn.add_argument(
        "--config",
        metavar="JSON",
        help="config deep-merged over the example's, as in rllib train file --config",
    )
    savn.set_defaults(func=import_weights)


def _frame_size_arguments(parser: argparse.ArgumentParser) -> None:
    # The defaults are the backend's (DEFAULT_CONFIG), named here without importing it.
    parser.add_argument(
        "--frame-width", type=common.positive_int, default=64, metavar="N", help="default 64"
    )
    parser.add_argument(
        "--frame-height", type=common.positive_int, default=64, metavar="N", help="default 64"
    )


def _backend(args: argparse.Namespace):
    """The MiniWorld backend of the frame size asked for; UsageError for a bad size."""
    from dve_rllib.navigation.backends.miniworld.backend import MiniWorldBackend

    config = {"frame_width": args.frame_width, "frame_height": args.frame_height}
    try:
        return MiniWorldBackend(config)
    except ValueError as err:
        raise common.UsageError(str(err)) from None


def _check_egl() -> bool:
    """False (with one error line) if MiniWorld cannot render on this machine."""
    from dve_rllib.navigation.backends.miniworld.backend import check_egl

    try:
        check_egl()
    except RuntimeError as err:
        common.print_error(err)
        return False
    return True


def export_miniworld(args: argparse.Namespace) -> int:
    from dve_rllib.navigation.backends.miniworld.export import (
        expand_scene_names,
        export_savn_offline,
    )

    out_dir = args.out
    try:
        names = expand_scene_names(args.scenes)
    except ValueError as err:
        raise common.UsageError(f"--scenes: {err}") from None
    if out_dir.exists() and not out_dir.is_dir():
        raise common.UsageError(f"{out_dir}: is an existing file; give a directory")
    backend = _backend(args)
    if not _check_egl():
        return common.EXIT_FAILED
    features = None if args.no_features else "random_projection"
    # MiniWorld prints notes (e.g. "Falling back to num_samples=4"): stdout is for the folders.
    with contextlib.redirect_stdout(sys.stderr):
        folders = export_savn_offline(
            backend, names, out_dir, features, savn_names=not args.miniworld_names
        )
    for folder in folders:
        print(folder)
    return common.EXIT_OK


def time_miniworld(args: argparse.Namespace) -> int:
    from dve_rllib.navigation.backends.miniworld.scenes import parse_scene_name

    try:
        parse_scene_name(args.scene)
    except ValueError as err:
        raise common.UsageError(f"--scene: {err}") from None
    backend = _backend(args)
    if not _check_egl():
        return common.EXIT_FAILED
    with contextlib.redirect_stdout(sys.stderr):  # MiniWorld's notes, as in export_miniworld
        start = time.perf_counter()
        scene = backend.load_scene(args.scene)
        built = time.perf_counter() - start
        keys = sorted(scene.successors)
        start = time.perf_counter()
        for key in keys:
            scene.observe(key)
        rendered = time.perf_counter() - start
    print(
        f"{args.scene}: {len(keys)} states, {len(scene.visible_objects)} visible objects, "
        f"built in {built:.2f} s; {len(keys) / rendered:.0f} frames/s at "
        f"{args.frame_width}x{args.frame_height}"
    )
    return common.EXIT_OK


def import_weights(args: argparse.Namespace) -> int:
    """``rllib navigation import-savn-weights``: one of SAVN's agents as a checkpoint."""
    from dve_rllib.experiments.savn_checkpoint import import_savn_weights
    from dve_rllib.navigation.savn.weights import SavnWeightsError

    output.quiet_logs()  # RLlib's deprecation note on building any RLModule
    overrides = parse_json_option(args.config, "--config") if args.config else None
    try:
        imported = import_savn_weights(
            args.weights, args.out, data_dir=args.data_dir, config=overrides
        )
    except SavnWeightsError as err:
        raise common.UsageError(str(err)) from None
    dropped = ", ".join(imported.dropped) or "none"
    print(
        f"{imported.checkpoint}: SAVN's {imported.kind} ({args.weights}) as a "
        f"{imported.algorithm} checkpoint with the settings of {imported.example}; "
        f"dropped (never read by SAVN's forward): {dropped}"
    )
    return common.EXIT_OK
