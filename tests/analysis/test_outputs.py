"""How the analyses write (``dve_rllib.analysis.outputs``): all files or none, JSON, PNG, Markdown."""

from __future__ import annotations

import io
import json
import os
import re

import numpy as np
import pytest

from dve_rllib.analysis import AnalysisError
from dve_rllib.analysis.outputs import (
    check_out_dir,
    figure_png,
    json_bytes,
    markdown_table,
    write_file,
    write_files,
)
from tests.analysis.synthetic import PNG_SIGNATURE
from tests.fresh_interpreter import modules_loaded_by, top_level


def test_check_out_dir_refuses_files_and_creates_nothing(tmp_path):
    a_file = tmp_path / "taken"
    a_file.write_text("")
    check_out_dir(tmp_path / "new" / "deeper")
    assert not (tmp_path / "new").exists()
    with pytest.raises(
        AnalysisError,
        match=re.escape(f"{a_file}: output path is an existing file; give a directory"),
    ):
        check_out_dir(a_file)
    with pytest.raises(
        AnalysisError,
        match=re.escape(f"{a_file / 'sub'}: output path is inside {a_file}, an existing file"),
    ):
        check_out_dir(a_file / "sub")


def test_write_files_writes_all_with_umask_permissions_and_no_temp_files(tmp_path):
    out = tmp_path / "new" / "out"
    written = write_files(out, {"a.txt": b"a", "b.bin": b"\x00\x01"})
    assert written == [out / "a.txt", out / "b.bin"]
    assert (out / "a.txt").read_bytes() == b"a" and (out / "b.bin").read_bytes() == b"\x00\x01"
    assert sorted(p.name for p in out.iterdir()) == ["a.txt", "b.bin"]
    umask = os.umask(0)
    os.umask(umask)
    assert (out / "a.txt").stat().st_mode & 0o777 == 0o666 & ~umask


def test_a_failed_write_leaves_every_existing_file(tmp_path):
    (tmp_path / "a.txt").write_text("old a")
    # The second file cannot be created (its directory does not exist): nothing is replaced.
    with pytest.raises(AnalysisError, match=f"{tmp_path}: cannot write the outputs"):
        write_files(tmp_path, {"a.txt": b"new a", "missing/b.txt": b"b"})
    assert (tmp_path / "a.txt").read_text() == "old a"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]  # no temp file left


def test_write_file_refuses_a_directory_and_prepares_its_parent(tmp_path):
    with pytest.raises(AnalysisError, match=f"{tmp_path}: is a directory; give a file path"):
        write_file(tmp_path, b"x")
    assert write_file(tmp_path / "sub" / "r.json", b"{}") == tmp_path / "sub" / "r.json"
    with pytest.raises(AnalysisError, match="output path exists and is not a directory"):
        write_file(tmp_path / "sub" / "r.json" / "x", b"{}")


def test_json_bytes_turns_numpy_values_and_paths_into_plain_json(tmp_path):
    report = {"a": np.arange(3), "b": np.float32(0.5), "c": np.int64(7), "d": tmp_path}
    assert json.loads(json_bytes(report)) == {"a": [0, 1, 2], "b": 0.5, "c": 7, "d": str(tmp_path)}
    with pytest.raises(TypeError, match="not JSON serializable: object"):
        json_bytes({"x": object()})


def test_markdown_table_aligns_and_escapes():
    table = markdown_table(["name", "value"], [["a|b", 1.5], ["c", 2]], align="lr")
    assert table.splitlines() == [
        "| name | value |",
        "| --- | ---: |",
        r"| a\|b | 1.5 |",
        "| c | 2 |",
    ]
    assert markdown_table(["x"], []) == "| x |\n| --- |"
    with pytest.raises(ValueError, match="one of 'l', 'r' per column"):
        markdown_table(["x", "y"], [], align="l")
    with pytest.raises(ValueError, match="a row of 1 cells for 2 columns"):
        markdown_table(["x", "y"], [["only"]])


def test_figure_png_keeps_the_figure_size_unless_cropped():
    import matplotlib.image
    from matplotlib.figure import Figure

    figure = Figure(figsize=(4, 3))
    figure.add_subplot().plot([0, 1], [1, 0])
    full = figure_png(figure, tight=False)
    assert full[:8] == PNG_SIGNATURE
    assert matplotlib.image.imread(io.BytesIO(full)).shape[:2] == (300, 400)
    assert figure_png(figure)[:8] == PNG_SIGNATURE


def test_the_analysis_package_imports_neither_ray_nor_torch():
    code = "import dve_rllib.analysis, dve_rllib.analysis.outputs, dve_rllib.analysis.errors"
    heavy = ("ray", "torch", "matplotlib", "sklearn")
    assert top_level(modules_loaded_by(code), heavy) == []
