"""Files: atomic writes with the umask's modes, the output guard, JSON with field paths."""

from __future__ import annotations

import errno
import json
import os
import stat
import tempfile
from pathlib import Path

import pytest

from backstep import io
from backstep.io import (
    FOLDER_MARKER,
    atomic_directory,
    atomic_path,
    atomic_paths,
    guard_outputs,
    load_json,
    load_rig,
    load_specimen,
    write_atomic,
)


@pytest.fixture
def umask():  # type: ignore[no-untyped-def]
    """Set a umask for one test and restore the old one."""
    old = os.umask(0o022)
    os.umask(old)
    yield lambda mask: os.umask(mask)
    os.umask(old)


def mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


@pytest.mark.parametrize("mask", [0o022, 0o077, 0o002])
def test_written_files_and_folders_get_the_mode_open_would_give(tmp_path, umask, mask):
    umask(mask)
    write_atomic(tmp_path / "a.json", "{}")
    assert mode(tmp_path / "a.json") == 0o666 & ~mask
    with atomic_directory(tmp_path / "out") as tmp:
        (tmp / "f.txt").write_text("x")
        (tmp / "sub").mkdir()
        (tmp / "sub" / "g.txt").write_text("y")
    assert mode(tmp_path / "out") == 0o777 & ~mask
    assert mode(tmp_path / "out" / "f.txt") == 0o666 & ~mask
    assert mode(tmp_path / "out" / "sub") == 0o777 & ~mask
    from backstep import plots

    plt = plots._plt()
    fig = plt.figure(figsize=(1, 1))
    plots.save_figure(fig, tmp_path / "f.png")
    assert mode(tmp_path / "f.png") == 0o666 & ~mask


def test_an_existing_file_keeps_its_mode(tmp_path, umask):
    umask(0o022)
    p = tmp_path / "d.json"
    p.write_text("old")
    p.chmod(0o640)
    write_atomic(p, "new")
    assert p.read_text() == "new" and mode(p) == 0o640


def test_nothing_is_left_when_the_writer_fails_or_is_interrupted(tmp_path):
    for exc in (RuntimeError("boom"), KeyboardInterrupt()):
        with pytest.raises(type(exc)):
            with atomic_path(tmp_path / "x.json") as tmp:
                tmp.write_text("half")
                raise exc
        with pytest.raises(type(exc)):
            with atomic_directory(tmp_path / "dir") as tmp:
                (tmp / "a.txt").write_text("half")
                raise exc
    assert list(tmp_path.iterdir()) == []


def test_a_new_folder_lists_what_the_toolkit_wrote_and_keeps_the_list(tmp_path):
    out = tmp_path / "out"
    with atomic_directory(out) as tmp:
        (tmp / "a.txt").write_text("a")
    with atomic_directory(out) as tmp:
        (tmp / "b.txt").write_text("b")
    marker = json.loads((out / FOLDER_MARKER).read_text())
    assert marker == {"schema": "backstep.folder/1", "files": ["a.txt", "b.txt"]}
    guard_outputs({}, {}, folders={"-o": out})  # a folder the toolkit wrote: no complaint


def test_a_read_only_folder_is_reported_as_that_folder(tmp_path, monkeypatch):
    def refuse(*_args, **kwargs):  # what mkstemp does in a folder without write permission
        raise PermissionError(errno.EACCES, "Permission denied",
                              str(Path(kwargs["dir"]) / ".x.json.k2j3h"))

    monkeypatch.setattr(tempfile, "mkstemp", refuse)
    monkeypatch.setattr(tempfile, "mkdtemp", refuse)
    for write in (lambda: write_atomic(tmp_path / "x.json", "{}"),
                  lambda: atomic_directory(tmp_path / "d").__enter__()):
        with pytest.raises(PermissionError) as exc:
            write()
        assert exc.value.filename == str(tmp_path)
        assert "cannot write in this folder (permission denied)" in exc.value.strerror


def test_a_read_only_file_is_not_replaced(tmp_path, monkeypatch):
    p = tmp_path / "keep.json"
    p.write_text("mine")
    monkeypatch.setattr(io.os, "access", lambda *_: False)  # root would pass os.access
    with pytest.raises(PermissionError, match="read-only file"):
        write_atomic(p, "new")
    assert p.read_text() == "mine"


def test_guard_refuses_an_output_that_is_an_input_by_any_path(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    Path("d.json").write_text("{}")
    Path("sub").mkdir()
    os.symlink(tmp_path / "d.json", "link.json")
    os.link("d.json", "hard.json")
    for out in ("d.json", "./d.json", "sub/../d.json", str(tmp_path / "d.json"), "link.json",
                "hard.json"):
        with pytest.raises(ValueError) as exc:
            guard_outputs({"--metrics-json": out}, {"DESIGN.json": "d.json"})
        msg = str(exc.value)
        assert msg.startswith(f"--metrics-json {out}: is the input DESIGN.json (d.json)"), msg
    guard_outputs({"--metrics-json": "m.json", "--plot": None}, {"DESIGN.json": "d.json",
                                                                "--rig": None})


def test_guard_refuses_two_outputs_that_are_one_file(tmp_path):
    with pytest.raises(ValueError, match="--plot .*x.png: is also the output -o"):
        guard_outputs({"-o": tmp_path / "x.png", "--plot": tmp_path / "./x.png"}, {})


def test_guard_protects_folders(tmp_path):
    out = tmp_path / "dsp"
    out.mkdir()
    guard_outputs({}, {}, folders={"-o": out})  # empty
    (out / "Makefile").write_text("my own")
    with pytest.raises(ValueError, match=r"-o .*dsp: holds files the toolkit did not write"
                                         r" \(Makefile\).*--force"):
        guard_outputs({}, {}, folders={"-o": out})
    guard_outputs({}, {}, folders={"-o": out}, force=True)
    (out / "design.json").write_text("{}")
    for force in (False, True):  # an input inside is protected whatever force says
        with pytest.raises(ValueError, match="holds the input DESIGN.json"):
            guard_outputs({}, {"DESIGN.json": out / "design.json"}, folders={"-o": out},
                          force=force)
    with pytest.raises(ValueError, match="is the input DESIGN.json"):
        guard_outputs({}, {"DESIGN.json": out / "design.json"}, folders={"-o": out / "design.json"})


def test_guard_knows_an_export_folder_by_its_manifest(tmp_path):
    out = tmp_path / "c"
    out.mkdir()
    (out / "bs_controller.c").write_text("")
    (out / "manifest.json").write_text(json.dumps({"schema": "backstep.export/1",
                                                   "files": ["bs_controller.c"]}))
    guard_outputs({}, {}, folders={"-o": out})
    (out / "notes.txt").write_text("")
    with pytest.raises(ValueError, match=r"\(notes.txt\)"):
        guard_outputs({}, {}, folders={"-o": out})


JSON_ERRORS = [
    ('{"gains": {"C1": 900, "C2": NaN}}', "gains.C2: NaN is not a finite number"),
    ('{"initial_state": [0, Infinity, 0]}', "initial_state[1]: Infinity is not a finite number"),
    ('{"a": [{"b": -Infinity}]}', "a[0].b: -Infinity is not a finite number"),
    ('{"u_max_V": 1e400}', "u_max_V: 1e400 is not a finite number"),
    ('{"n": 1' + "0" * 400 + "}", "n: 100000000000000000000000... is not a finite number"),
    ("[" * 100000 + "]" * 100000, "nested too deeply"),
    ("", "empty file"),
    ("{nope", "not valid JSON (line 1"),
    ("[1, 2]", "expected a JSON object"),
]


@pytest.mark.parametrize(("text", "needle"), JSON_ERRORS)
def test_json_errors_name_the_file_and_the_field(tmp_path, text, needle):
    p = tmp_path / "d.json"
    p.write_text(text)
    with pytest.raises(ValueError) as exc:
        load_json(p)
    assert str(exc.value).startswith(f"{p}: ") and needle in str(exc.value)


def test_json_files_that_cannot_be_read(tmp_path):
    (tmp_path / "latin.json").write_bytes(b'{"name": "\xe9"}')
    with pytest.raises(ValueError, match="latin.json: not UTF-8 text"):
        load_json(tmp_path / "latin.json")
    with pytest.raises(ValueError, match="is a folder"):
        load_json(tmp_path)
    with pytest.raises(ValueError, match="missing.json: file not found"):
        load_json(tmp_path / "missing.json")
    (tmp_path / "bom.json").write_bytes(b'\xef\xbb\xbf{"a": 1}')
    assert load_json(tmp_path / "bom.json") == {"a": 1}


@pytest.mark.parametrize(("call", "error", "needle"), [
    (lambda p: write_atomic(p / "x.json", {"a": 1}), TypeError, "data: expected str or bytes"),
    (lambda p: write_atomic(None, "x"), TypeError, "path: expected a file name"),
    (lambda p: load_json(3), TypeError, "path: expected a file name"),
    (lambda p: load_rig(None), TypeError, "rig: expected a file name"),
    (lambda p: load_rig(p / "missing.toml"), ValueError, "file not found \\(expected 'paper'"),
    (lambda p: load_specimen(p / "s.json", rig="paper"), TypeError, "rig: expected a backstep.rig.Rig"),
    (lambda p: guard_outputs(["-o", "x"], {}), TypeError, "outputs: expected a mapping"),
    (lambda p: guard_outputs({"-o": 3}, {}), TypeError, "-o: expected a file name"),
    (lambda p: atomic_directory(p / "f.txt").__enter__(), NotADirectoryError, "not a folder"),
    (lambda p: atomic_path(p).__enter__(), IsADirectoryError, "is a folder"),
])
def test_misuse_of_the_api(tmp_path, call, error, needle):
    (tmp_path / "f.txt").write_text("")
    with pytest.raises(error, match=needle):
        call(tmp_path)


def test_rig_toml_errors_name_the_file(tmp_path):
    p = tmp_path / "rig.toml"
    p.write_text("[actuator\n")
    with pytest.raises(ValueError, match="rig.toml: not valid TOML"):
        load_rig(p)
    p.write_text("name = 'x'\n")
    with pytest.raises(ValueError, match="rig.toml: rig: missing section 'actuator'"):
        load_rig(p)


def test_json_duplicate_keys_huge_integers_and_toml_dates_are_named(tmp_path):
    p = tmp_path / "d.json"
    p.write_text('{"a": {"b": 1, "b": 2}}')
    with pytest.raises(ValueError, match="d.json: the key 'b' appears twice in one object"):
        load_json(p)
    p.write_text('{"a": [1, ' + "7" * 5000 + "]}")
    with pytest.raises(ValueError, match=r"d.json: a\[1\]: 7+\.\.\. is not a finite number"):
        load_json(p)
    r = tmp_path / "r.toml"
    r.write_text("[actuator]\nmass_kg = 2026-12-18\n")
    with pytest.raises(ValueError, match="r.toml: actuator.mass_kg: a date or time \\(2026-12-18\\)"):
        load_rig(r)
    r.write_text("[actuator]\nmass_kg = " + "7" * 5000 + "\n")
    with pytest.raises(ValueError, match="r.toml: a number with thousands of digits"):
        load_rig(r)


def test_an_empty_file_name_is_a_value_error(tmp_path):
    with pytest.raises(ValueError, match="path: expected a file or folder name, got an empty one"):
        write_atomic("", "x")
    with pytest.raises(ValueError, match="-o: expected a file or folder name"):
        guard_outputs({"-o": ""}, {})


def test_atomic_paths_write_all_outputs_or_none(tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.png"
    with pytest.raises(KeyboardInterrupt):
        with atomic_paths(a, None, b) as (ta, none, tb):
            assert none is None and ta is not None and tb is not None
            ta.write_text("a")  # the first output is complete ...
            raise KeyboardInterrupt  # ... when the second is interrupted
    assert list(tmp_path.iterdir()) == []
    b.write_text("old")
    with atomic_paths(a, b) as (ta, tb):
        ta.write_text("a")
        tb.write_text("b")
        assert b.read_text() == "old"  # nothing replaced before the block ends
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "b.png"]
    assert b.read_text() == "b"
