"""A fake ``ai2thor.controller.Controller`` that replays a recorded scene, for the backend tests.

The recording (``data/ai2thor_fake_scene.json``) is in AI2-THOR 5.0.0's
metadata format: ``reachablePositions`` is what ``GetReachablePositions``
returns in ``metadata["actionReturn"]`` (``{x, y, z}`` with the float noise
Unity prints), ``objects`` are ``metadata["objects"]`` entries (``objectId``
like ``"Toaster|+00.50|+00.90|+01.75"``, ``objectType``, ``position``, ...),
``initialAgent`` is ``metadata["agent"]`` after ``reset`` and ``visibility``
lists, per SAVN state key, the objectIds whose ``visible`` is True there.

The scene is synthetic, not recorded from a real simulator (no Unity build
can be run here): ``synthetic_recording`` below made it, and ``python
tests/navigation/fake_ai2thor.py`` writes it again. Its layout, in
metres (x to the right, z up; # is not reachable)::

    z = 1.50    A(-0.50)  B(-0.25)  C(0.00)  D(0.25)
    z = 1.25    E(-0.50)     #      G(0.00)  H(0.25)      # = table with the Bowl
    z = 1.00    I(-0.50)  J(-0.25)  K(0.00)     #         # = counter corner

Its visibility rule: the camera is 0.675 m above the agent's y; an object
is visible iff its horizontal distance is at most 1.5 m, its bearing is
within 45 degrees of the heading (0 = +z, 90 = +x) and its depression angle
seen from the camera within 45 degrees of the horizon (positive = down).
The Microwave is out of range everywhere.

The fake answers ``reset(scene)``, ``step(action=...)`` (or a dict) for
``GetReachablePositions``, ``Teleport`` and ``TeleportFull`` (success iff the
position is a recorded reachable one, as AI2-THOR's collision check would
say), ``stop()``, and keeps ``last_event`` (``.metadata``, ``.frame``: a
deterministic uint8 image of the pose, None when ``renderImage=False``).
Other actions raise ValueError, as ai2thor does for an InvalidAction.
"""

from __future__ import annotations

import copy
import json
import math
import re
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from dve_rllib.navigation.lattice import HORIZONS, ROTATIONS, state_key

FIXTURE = Path(__file__).with_name("data") / "ai2thor_fake_scene.json"
SCENE = "FloorPlan1_physics"
AGENT_Y = 0.9009992
CAMERA_HEIGHT = 0.675

# (x, z) of the reachable grid points, as the module docstring draws them.
POINTS = {
    "A": (-0.50, 1.50),
    "B": (-0.25, 1.50),
    "C": (0.00, 1.50),
    "D": (0.25, 1.50),
    "E": (-0.50, 1.25),
    "G": (0.00, 1.25),
    "H": (0.25, 1.25),
    "I": (-0.50, 1.00),
    "J": (-0.25, 1.00),
    "K": (0.00, 1.00),
}
BLOCKED = {"table": (-0.25, 1.25), "counter": (0.25, 1.00)}


def object_id(object_type: str, x: float, y: float, z: float) -> str:
    """AI2-THOR's objectId form: ``"Type|+00.50|+00.90|-01.25"``."""
    return f"{object_type}|{x:+06.2f}|{y:+06.2f}|{z:+06.2f}"


# type, position (x, y, z)
_OBJECTS = [
    ("Toaster", (0.50, 0.90, 1.75)),
    ("Bowl", (-0.25, 0.78, 1.25)),
    ("CoffeeMachine", (-0.85, 0.90, 1.00)),
    ("Fridge", (0.55, 0.00, 0.80)),
    ("Microwave", (2.40, 1.50, 3.10)),
]


def _noisy(value: float) -> float:
    # Unity reports grid coordinates with float noise (1.2500001, -0.49999997).
    return float(np.float32(value + (1e-7 if value >= 0 else 3e-8)))


def visible_by_rule(agent: tuple[float, float, int, int], position: tuple[float, float, float]):
    """The synthetic scene's visibility rule (see the module docstring)."""
    x, z, rotation, horizon = agent
    dx, dz = position[0] - x, position[2] - z
    distance = math.hypot(dx, dz)
    if distance > 1.5 or distance == 0:
        return False
    bearing = math.degrees(math.atan2(dx, dz))
    if abs((bearing - rotation + 180) % 360 - 180) > 45:
        return False
    depression = math.degrees(math.atan2(AGENT_Y + CAMERA_HEIGHT - position[1], distance))
    return abs(depression - horizon) <= 45


def synthetic_recording() -> dict[str, Any]:
    """The recording of the module docstring's scene, in AI2-THOR 5's metadata format."""
    objects = []
    for object_type, (x, y, z) in _OBJECTS:
        objects.append(
            {
                "name": f"{object_type}_{zlib.crc32(object_type.encode()) % 10**8:08d}",
                "objectId": object_id(object_type, x, y, z),
                "objectType": object_type,
                "position": {"x": x, "y": y, "z": z},
                "rotation": {"x": 0.0, "y": 270.0, "z": 0.0},
                "visible": False,
                "distance": 0.0,
                "receptacle": object_type in ("Bowl", "Fridge", "Microwave"),
                "pickupable": object_type == "Bowl",
                "openable": object_type in ("Fridge", "Microwave"),
            }
        )
    visibility: dict[str, list[str]] = {}
    for x, z in sorted(POINTS.values()):
        for rotation in ROTATIONS:
            for horizon in HORIZONS:
                seen = [
                    entry["objectId"]
                    for entry in objects
                    if visible_by_rule(
                        (x, z, rotation, horizon),
                        tuple(entry["position"][axis] for axis in "xyz"),
                    )
                ]
                if seen:
                    visibility[state_key(x, z, rotation, horizon)] = seen
    return {
        "format": "AI2-THOR 5.0.0 metadata; synthetic scene (see fake_ai2thor.py)",
        "sceneName": SCENE,
        "initialAgent": {
            "name": "agent",
            "position": {"x": 0.0, "y": AGENT_Y, "z": _noisy(1.0)},
            "rotation": {"x": 0.0, "y": 90.0, "z": 0.0},
            "cameraHorizon": 0.0,
            "isStanding": True,
            "inHighFrictionArea": False,
        },
        "reachablePositions": [
            {"x": _noisy(x), "y": AGENT_Y, "z": _noisy(z)} for x, z in sorted(POINTS.values())
        ],
        "objects": objects,
        "visibility": visibility,
    }


def load_recording(path: Path = FIXTURE) -> dict[str, Any]:
    return json.loads(Path(path).read_text())


def frame_of(scene: str, key: str, width: int, height: int) -> np.ndarray:
    """The fake's deterministic frame of a pose."""
    rng = np.random.default_rng(zlib.crc32(f"{scene}|{key}".encode()))
    return rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8)


class FakeEvent:
    def __init__(self, metadata: dict[str, Any], frame: np.ndarray | None):
        self.metadata = metadata
        self.frame = frame


class FakeController:
    """Replays a recording; ``actions`` lists every step's action dict."""

    def __init__(
        self,
        recording: dict[str, Any],
        *,
        failing_positions=(),
        frame_size: tuple[int, int] | None = None,
        **kwargs,
    ):
        self.recording = recording
        self.init_kwargs = dict(kwargs)
        self.width = int(kwargs.get("width", 300))
        self.height = int(kwargs.get("height", 300))
        self.frame_size = frame_size  # (width, height) of the frames, if not the requested one
        self.failing = {(round(x, 2), round(z, 2)) for x, z in failing_positions}
        self.reachable = {
            (round(p["x"], 2), round(p["z"], 2)): p for p in recording["reachablePositions"]
        }
        self.actions: list[dict[str, Any]] = []
        self.resets: list[str] = []
        self.stopped = False
        self.scene: str | None = None
        self.last_event: FakeEvent | None = None
        self.reset(kwargs.get("scene") or recording["sceneName"])

    # ai2thor's Controller.normalize_scene
    @staticmethod
    def normalize_scene(scene: str) -> str:
        return scene + "_physics" if re.match(r"^FloorPlan[0-9]+$", scene) else scene

    def reset(self, scene: str | None = None, **init_params):
        scene = self.normalize_scene(scene or self.scene)
        if scene != self.recording["sceneName"]:
            raise ValueError(
                f"\nScene '{scene}' not contained in build (scene names are case sensitive)."
                f"\nPlease choose one of the following scene names:\n\n"
                f"{self.recording['sceneName']}"
            )
        self.resets.append(scene)
        self.scene = scene
        agent = self.recording["initialAgent"]
        self.pose = {
            "position": dict(agent["position"]),
            "rotation": dict(agent["rotation"]),
            "cameraHorizon": float(agent["cameraHorizon"]),
        }
        self.last_event = self._event("Initialize", True, "", None, render=True)
        return self.last_event

    def stop(self):
        self.stopped = True

    def step(self, action=None, **action_args):
        action = copy.deepcopy(action) if isinstance(action, dict) else {"action": action}
        action.update(action_args)
        self.actions.append(action)
        name = action.get("action")
        render = action.get("renderImage", True)
        if name == "GetReachablePositions":
            positions = copy.deepcopy(self.recording["reachablePositions"])
            self.last_event = self._event(name, True, "", positions, render)
        elif name in ("Teleport", "TeleportFull"):
            self.last_event = self._teleport(name, action, render)
        else:
            raise ValueError(f"Invalid action: {name!r} (the fake replays no other actions)")
        return self.last_event

    def _teleport(self, name: str, action: dict[str, Any], render: bool) -> FakeEvent:
        if name == "TeleportFull":
            missing = [
                k for k in ("position", "rotation", "horizon", "standing") if k not in action
            ]
            if missing:
                raise ValueError(f"MissingArguments: TeleportFull needs {missing}")
        position = action.get("position") or {k: action[k] for k in "xyz" if k in action}
        position = {**self.pose["position"], **position}
        rotation = action.get("rotation", self.pose["rotation"])
        if not isinstance(rotation, dict):
            rotation = {"x": 0.0, "y": float(rotation), "z": 0.0}
        point = (round(position["x"], 2), round(position["z"], 2))
        if point not in self.reachable or point in self.failing:
            message = (
                f"Teleport position ({position['x']}, {position['y']}, {position['z']}) "
                "collides with the scene or is outside it"
            )
            return self._event(name, False, message, None, render)
        self.pose = {
            "position": {"x": position["x"], "y": self.reachable[point]["y"], "z": position["z"]},
            "rotation": {"x": 0.0, "y": float(rotation["y"]) % 360, "z": 0.0},
            "cameraHorizon": float(action.get("horizon", self.pose["cameraHorizon"])),
        }
        return self._event(name, True, "", None, render)

    def pose_key(self) -> str:
        p = self.pose
        return state_key(
            p["position"]["x"], p["position"]["z"], p["rotation"]["y"], p["cameraHorizon"]
        )

    def _event(self, name, success, message, action_return, render) -> FakeEvent:
        key = self.pose_key()
        visible = set(self.recording["visibility"].get(key, ()))
        objects = []
        for entry in self.recording["objects"]:
            entry = copy.deepcopy(entry)
            entry["visible"] = entry["objectId"] in visible
            entry["distance"] = math.hypot(
                entry["position"]["x"] - self.pose["position"]["x"],
                entry["position"]["z"] - self.pose["position"]["z"],
            )
            objects.append(entry)
        agent = {**self.recording["initialAgent"], **copy.deepcopy(self.pose)}
        metadata = {
            "sceneName": self.scene,
            "lastAction": name,
            "lastActionSuccess": bool(success),
            "errorMessage": message,
            "errorCode": None,
            "actionReturn": action_return,
            "agent": agent,
            "objects": objects,
            "screenWidth": self.width,
            "screenHeight": self.height,
            "fov": float(self.init_kwargs.get("fieldOfView", 90.0)),
        }
        frame = None
        if render:
            width, height = self.frame_size or (self.width, self.height)
            frame = frame_of(self.scene, key, width, height)
        return FakeEvent(metadata, frame)


class FakeFactory:
    """A ``controller_factory``: builds FakeControllers and keeps them in ``instances``."""

    def __init__(self, recording: dict[str, Any] | None = None, **options):
        self.recording = recording if recording is not None else load_recording()
        self.options = options
        self.instances: list[FakeController] = []

    def __call__(self, **kwargs) -> FakeController:
        controller = FakeController(self.recording, **self.options, **kwargs)
        self.instances.append(controller)
        return controller


if __name__ == "__main__":
    FIXTURE.parent.mkdir(parents=True, exist_ok=True)
    FIXTURE.write_text(json.dumps(synthetic_recording(), indent=1) + "\n")
    print(FIXTURE)
