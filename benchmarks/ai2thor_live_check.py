"""Check the live AI2-THOR backend against a real simulator (run by hand; needs a build).

Builds the ``ai2thor`` backend, loads one scene (which sweeps every lattice
state for visibility: tens of seconds to minutes), prints the lattice size
and the object types seen, then runs random actions through NavigationEnv
and prints env steps/s. Needs ``pip install -e ".[thor]"`` and an AI2-THOR
build on disk (``~/.ai2thor/releases/thor-<platform>-<commit>/`` with its
``metadata.json``, or ``--local-executable-path``); without one it prints
what is missing and exits with status 2.

    python benchmarks/ai2thor_live_check.py                      # FloorPlan1, CloudRendering
    python benchmarks/ai2thor_live_check.py --scene FloorPlan301 --steps 500
    python benchmarks/ai2thor_live_check.py --platform Linux64 --x-display :0
    python benchmarks/ai2thor_live_check.py --local-executable-path ~/thor/thor-CloudRendering-<c>
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from dve_rllib.navigation import task  # noqa: E402
from dve_rllib.navigation.backends.ai2thor import backend as ai2thor_backend  # noqa: E402
from dve_rllib.navigation.env import NavigationEnv  # noqa: E402
from dve_rllib.navigation.lattice import HORIZONS, ROTATIONS, parse_key  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scene", default="FloorPlan1_physics", help="one of SAVN's scenes")
    parser.add_argument("--platform", default="CloudRendering", choices=ai2thor_backend.PLATFORMS)
    parser.add_argument("--local-executable-path", default=None)
    parser.add_argument("--commit-id", default=None)
    parser.add_argument("--x-display", default=None, help="for --platform Linux64, e.g. :0")
    parser.add_argument("--width", type=int, default=300)
    parser.add_argument("--height", type=int, default=300)
    parser.add_argument("--steps", type=int, default=200, help="random env steps to time")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cache-dir", default=None, help="keep the built lattice here")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")

    try:
        scene_name = ai2thor_backend.savn_scene_name(args.scene)
    except ValueError as error:
        parser.error(str(error))
    config = {
        "backend": "ai2thor",
        "platform": args.platform,
        "local_executable_path": args.local_executable_path,
        "commit_id": args.commit_id,
        "x_display": args.x_display,
        "frame_width": args.width,
        "frame_height": args.height,
        "cache_dir": args.cache_dir,
        # Every step renders, so steps/s measures the simulator, not the frame cache.
        "frame_cache_size": 0,
        "scenes": [scene_name],
        "room_types": [task.room_type_of(scene_name)],
        "split": "train",
        "seed": args.seed,
    }
    try:
        # The env builds the backend, so the scene is loaded in its one Controller.
        env = NavigationEnv(config)
    except (ai2thor_backend.MissingBuildError, ImportError) as error:
        print(f"ai2thor_live_check: {error}", file=sys.stderr)
        return 2
    backend = env.backend
    print(f"build: {backend.build}")
    try:
        start = time.perf_counter()
        scene = backend.load_scene(scene_name)
        built = time.perf_counter() - start
        points = {(parse_key(k).x, parse_key(k).z) for k in scene.successors}
        print(
            f"{scene_name} (AI2-THOR {ai2thor_backend.thor_scene_name(scene_name)}): "
            f"{len(points)} grid points x {len(ROTATIONS)} headings x {len(HORIZONS)} horizons "
            f"= {len(scene.successors)} states, {len(scene.visible_objects)} visible objects, "
            f"built in {built:.1f} s"
        )
        print(f"object types: {', '.join(sorted(scene.object_types()))}")
        targets = sorted(set(env.targets_by_room[scene.room_type]) & scene.object_types())
        print(f"targets in this scene: {', '.join(targets) or 'none'}")
        if not targets:
            print("no target class of the room type is visible anywhere", file=sys.stderr)
            return 1

        rng = np.random.default_rng(args.seed)
        env.reset(seed=args.seed)
        episodes = successes = 0
        start = time.perf_counter()
        for _ in range(args.steps):
            _, _, terminated, truncated, info = env.step(int(rng.integers(env.action_space.n)))
            if terminated or truncated:
                episodes += 1
                successes += bool(info["success"])
                env.reset()
        elapsed = time.perf_counter() - start
        print(
            f"{args.steps} random env steps in {elapsed:.2f} s: {args.steps / elapsed:.1f} "
            f"steps/s at {args.width}x{args.height}, no frame cache ({episodes} episodes ended, "
            f"{successes} successful)"
        )
    finally:
        backend.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
