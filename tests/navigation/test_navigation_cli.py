"""``rllib navigation export-miniworld`` and ``time-miniworld``: refusals, a real export, a timing.

The bad-input cases are refused before MiniWorld is imported or anything is
written; the real runs use the frame size of test_miniworld_backend, so the
process keeps one MiniWorld world.
"""

from __future__ import annotations

import pytest

from dve_rllib.navigation.backends.miniworld.backend import DEFAULT_CONFIG
from dve_rllib.navigation.backends.offline import savn_format
from tests.cli.in_process import rllib
from tests.fresh_interpreter import modules_loaded_by, top_level

SCENE = "miniworld_bathroom_21"  # SAVN's name: FloorPlan421
SIZE = ("--frame-width", "48", "--frame-height", "40")


def one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rllib: error: "), err
    return lines[0]


def test_the_parser_imports_neither_ray_nor_miniworld():
    code = (
        "from dve_rllib.cli.main import build_parser\n"
        "build_parser().parse_args(['navigation', 'export-miniworld', '--out', 'out', '--scenes', 'x'])"
    )
    assert top_level(modules_loaded_by(code), ("ray", "miniworld", "pyglet")) == []


def test_frame_size_defaults_are_the_backends():
    from dve_rllib.cli.main import build_parser

    args = build_parser().parse_args(["navigation", "export-miniworld", "--out", "out", "--scenes", SCENE])
    assert (args.frame_width, args.frame_height) == (
        DEFAULT_CONFIG["frame_width"],
        DEFAULT_CONFIG["frame_height"],
    )


@pytest.mark.parametrize(
    "argv, expected",
    [
        (["--out", "{out}", "--scenes", "miniworld_kitchen_31"], "--scenes: "),
        (["--out", "{out}", "--scenes", "FloorPlan1"], "miniworld_<room_type>_<id>"),
        (["--out", "{out}", "--scenes", "split:dev"], "split 'dev': allowed are train, val, test"),
        (["--out", "{out}", "--scenes", "split:val:garage"], "room type 'garage'"),
        (["--out", "{out}", "--scenes", SCENE, "--frame-width", "4"], "frame_width 4: allowed are"),
        (["--out", "{file}", "--scenes", SCENE], "is an existing file; give a directory"),
    ],
)
def test_bad_input_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys, argv, expected):
    (tmp_path / "a_file").write_text("")
    fill = {"{out}": str(tmp_path / "out"), "{file}": str(tmp_path / "a_file")}
    status, out, err = rllib(
        capsys, "navigation", "export-miniworld", *(fill.get(a, a) for a in argv)
    )
    assert status == 2, err
    assert expected in one_error_line(err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]


def test_the_output_folder_is_required(capsys):
    """argparse's own usage error, as for every missing argument of every rllib command."""
    status, _, err = rllib(capsys, "navigation", "export-miniworld", "--scenes", SCENE)
    assert status == 2
    assert "the following arguments are required: --out" in err


def test_time_miniworld_refuses_a_bad_scene(capsys):
    status, _, err = rllib(capsys, "navigation", "time-miniworld", "--scene", "kitchen_1")
    assert status == 2 and "--scene: " in one_error_line(err)


def test_export_writes_savn_format_under_savn_names(tmp_path, capsys):
    status, out, err = rllib(
        capsys,
        "navigation",
        "export-miniworld",
        "--out",
        str(tmp_path),
        "--scenes",
        SCENE,
        *SIZE,
        "--no-features",
    )
    assert status == 0, err
    folder = tmp_path / "FloorPlan421"
    assert out.splitlines() == [str(folder)]
    assert sorted(p.name for p in folder.iterdir()) == [
        "graph.json",
        "grid.json",
        "images.hdf5",
        "visible_object_map.json",
    ]
    scene = savn_format.load_scene(tmp_path, "FloorPlan421", images_file_name="images.hdf5")
    key = scene.start_states()[0]
    assert scene.observe(key).shape == (40, 48, 3)
    assert len(scene.visible_objects) >= 2


def test_time_miniworld_prints_one_line(capsys):
    status, out, err = rllib(capsys, "navigation", "time-miniworld", "--scene", SCENE, *SIZE)
    assert status == 0, err
    assert out.startswith(f"{SCENE}: ") and "frames/s at 48x40" in out
