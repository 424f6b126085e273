"""Files: rigs (TOML), specimen models (JSON), atomic writes, and the output guard.

Every loader raises ``ValueError`` with the file name and the offending field, so the
CLI can print it as one line. Every writer is atomic (a temporary file or folder beside
the target, renamed into place only when complete) and leaves the mode a plain
``open()`` or ``mkdir()`` would have given (the umask; an existing file keeps its mode).
Folders written by :func:`atomic_directory` carry a small list of the files the toolkit
wrote (:data:`FOLDER_MARKER`), so :func:`guard_outputs` can tell them from a user's own.

Examples
--------
>>> import tempfile, pathlib
>>> folder = pathlib.Path(tempfile.mkdtemp())
>>> write_atomic(folder / "a.json", '{"x": 1}')
>>> load_json(folder / "a.json")
{'x': 1}
>>> guard_outputs({"-o": folder / "a.json"}, {"DATA.csv": folder / "./a.json"})  # doctest: +ELLIPSIS
Traceback (most recent call last):
...
ValueError: -o .../a.json: is the input DATA.csv (.../a.json); refusing to write over an input
"""

from __future__ import annotations

import datetime as _dt
import errno
import json
import math
import os
import shutil
import signal
import stat
import sys
import tempfile
import tomllib
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from backstep.rig import Rig, paper_rig
from backstep.specimen import SpecimenModel, specimen_from_dict
from backstep.tables import require_regular_file

__all__ = ["load_rig", "load_specimen", "load_json", "write_atomic", "atomic_path",
           "atomic_paths", "atomic_directory", "guard_outputs", "plain_mode", "SPECIMEN_SCHEMA", "FOLDER_MARKER"]

SPECIMEN_SCHEMA = "backstep.specimen/1"
#: The list of files the toolkit wrote into a folder (JSON, ``{"schema", "files"}``).
FOLDER_MARKER = ".backstep-files.json"
FOLDER_SCHEMA = "backstep.folder/1"

PathLike = str | os.PathLike[str]


def _as_path(name: str, value: Any) -> Path:
    if isinstance(value, bool) or not isinstance(value, str | os.PathLike):
        raise TypeError(f"{name}: expected a file name (str or Path), got {value!r}")
    if str(value) == "":  # a user's empty argument: a value error, one line in the CLI
        raise ValueError(f"{name}: expected a file or folder name, got an empty one ({value!r})")
    return Path(value)


def _umask() -> int:
    # The only portable way to read it is to set it; the CLI is single-threaded.
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def plain_mode(path: PathLike, *, folder: bool = False) -> int:
    """The permission bits ``open(path, "w")`` (or ``mkdir``) would leave on ``path``.

    An existing file keeps its mode; a new one gets 0o666 (folders 0o777) less the umask.

    Examples
    --------
    >>> import os
    >>> old = os.umask(0o027)
    >>> oct(plain_mode("/nonexistent/x.json")), oct(plain_mode("/nonexistent/d", folder=True))
    ('0o640', '0o750')
    >>> _ = os.umask(old)
    """
    p = _as_path("path", path)
    try:
        return stat.S_IMODE(p.stat().st_mode)
    except OSError:
        return (0o777 if folder else 0o666) & ~_umask()


def _folder_error(folder: Path, exc: OSError) -> OSError:
    """The OS error about the folder the user named, not about a hidden temporary file."""
    reason = (exc.strerror or type(exc).__name__).lower()
    return OSError(exc.errno, f"cannot write in this folder ({reason})", str(folder))


def _prepare_folder(folder: Path) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise NotADirectoryError(errno.ENOTDIR, "exists and is not a folder", str(folder)) from None
    except OSError as exc:
        raise _folder_error(folder, exc) from None


@contextmanager
def atomic_path(path: PathLike) -> Iterator[Path]:
    """A temporary file name beside ``path``; renamed onto ``path`` if the block succeeds.

    The caller writes the temporary file (any way it likes: ``savefig``, ``write_text``).
    On success it gets :func:`plain_mode` and replaces ``path`` in one rename; on any
    exception (Ctrl-C included) it is removed and ``path`` is untouched. A read-only
    ``path`` is refused, as ``open()`` would refuse it.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> target = pathlib.Path(tempfile.mkdtemp()) / "out.txt"
    >>> with atomic_path(target) as tmp:
    ...     _ = tmp.write_text("done")
    >>> target.read_text()
    'done'
    """
    path = _as_path("path", path)
    if path.is_dir():
        raise IsADirectoryError(errno.EISDIR, "is a folder, expected a file name", str(path))
    if path.exists() and not os.access(path, os.W_OK):
        raise PermissionError(errno.EACCES, "read-only file, not replaced", str(path))
    folder = path.parent
    _prepare_folder(folder)
    try:
        fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix, dir=folder)
    except OSError as exc:
        raise _folder_error(folder, exc) from None
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        os.chmod(tmp, plain_mode(path))
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


@contextmanager
def _stop_signals_held() -> Iterator[None]:
    """SIGINT, SIGTERM and SIGHUP held back (delivered afterwards) in the main thread."""
    held = {signal.SIGINT, signal.SIGTERM, signal.SIGHUP}
    try:
        previous = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    except (AttributeError, OSError, ValueError):  # no POSIX signal masks here
        yield
        return
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


@contextmanager
def atomic_paths(*paths: PathLike | None) -> Iterator[list[Path | None]]:
    """Temporary names beside several outputs, renamed onto them together: all or none.

    Like :func:`atomic_path` for each (``None`` stays ``None``), but the renames happen
    only when the whole block succeeds, one after the other with Ctrl-C, SIGTERM and
    SIGHUP held back until the last is done; on any exception every temporary file is
    removed and no output appears (a figure without its design file, say).

    Examples
    --------
    >>> import tempfile, pathlib
    >>> folder = pathlib.Path(tempfile.mkdtemp())
    >>> with atomic_paths(folder / "a.txt", None, folder / "b.txt") as (a, none, b):
    ...     _ = a.write_text("a"), b.write_text("b")
    >>> sorted(p.name for p in folder.iterdir()), none
    (['a.txt', 'b.txt'], None)
    """
    entered: list[tuple[Any, Path | None]] = []
    try:
        for p in paths:
            if p is None:
                entered.append((None, None))
                continue
            ctx = atomic_path(p)
            entered.append((ctx, ctx.__enter__()))
        yield [tmp for _, tmp in entered]
    except BaseException:
        info = sys.exc_info()
        for ctx, _ in reversed(entered):
            if ctx is not None:
                ctx.__exit__(*info)  # removes its temporary file
        raise
    with _stop_signals_held():
        for ctx, _ in entered:
            if ctx is not None:
                ctx.__exit__(None, None, None)  # chmod and rename


def write_atomic(path: PathLike, data: str | bytes) -> None:
    """Write ``data`` (text as UTF-8, or bytes) to ``path`` atomically (:func:`atomic_path`)."""
    if not isinstance(data, str | bytes):
        raise TypeError(f"data: expected str or bytes, got {type(data).__name__}")
    with atomic_path(path) as tmp:
        if isinstance(data, bytes):
            tmp.write_bytes(data)
        else:
            tmp.write_text(data, encoding="utf-8")


def _marker_files(folder: Path) -> set[str]:
    """Files the toolkit says it wrote into ``folder`` (its marker, export-c's manifest)."""
    known: set[str] = set()
    for name, key in ((FOLDER_MARKER, FOLDER_SCHEMA), ("manifest.json", "backstep.export/")):
        try:
            doc = json.loads((folder / name).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        if isinstance(doc, dict) and str(doc.get("schema", "")).startswith(key) and isinstance(
                doc.get("files"), list):
            known |= {str(f) for f in doc["files"]} | {name}
    return known


@contextmanager
def atomic_directory(path: PathLike) -> Iterator[Path]:
    """Build files in a temporary sibling folder; move them into ``path`` only on success.

    A new ``path`` appears in one rename, complete or not at all; into an existing one
    the files are moved one by one (files already there and not rewritten stay). The
    folder gets :data:`FOLDER_MARKER`, the list of every file the toolkit wrote there.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> out = pathlib.Path(tempfile.mkdtemp()) / "results"
    >>> with atomic_directory(out) as tmp:
    ...     _ = (tmp / "a.txt").write_text("a")
    >>> sorted(p.name for p in out.iterdir())
    ['.backstep-files.json', 'a.txt']
    """
    path = _as_path("path", path)
    if path.exists() and not path.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, "exists and is not a folder", str(path))
    _prepare_folder(path.parent)
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    except OSError as exc:
        raise _folder_error(path.parent, exc) from None
    try:
        yield tmp
        written = sorted(p.relative_to(tmp).as_posix() for p in tmp.rglob("*") if not p.is_dir())
        files = sorted((set(written) | (_marker_files(path) - {FOLDER_MARKER}
                                        if path.is_dir() else set())) - {FOLDER_MARKER})
        (tmp / FOLDER_MARKER).write_text(json.dumps({"schema": FOLDER_SCHEMA, "files": files},
                                                    indent=1) + "\n", encoding="utf-8")
        if not path.exists():
            os.chmod(tmp, plain_mode(path, folder=True))
            os.replace(tmp, path)
        else:
            for item in sorted(tmp.rglob("*")):
                target = path / item.relative_to(tmp)
                if item.is_dir():
                    target.mkdir(exist_ok=True)
                else:
                    os.replace(item, target)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def _resolved(p: Path) -> Path:
    try:
        return p.resolve()
    except (OSError, RuntimeError):  # a symlink loop
        raise ValueError(f"{p}: cannot resolve the path (a symbolic link loop?)") from None


def _same_file(a: Path, b: Path) -> bool:
    try:
        if os.path.samefile(a, b):  # hard links, symlinks, ./x against x
            return True
    except OSError:
        pass
    return _resolved(a) == _resolved(b)


def _foreign_files(folder: Path, limit: int = 4) -> list[str]:
    """Up to ``limit`` files in ``folder`` the toolkit did not write (stops early)."""
    known = _marker_files(folder) | {FOLDER_MARKER}
    found: list[str] = []
    for root, dirs, names in os.walk(folder):
        dirs.sort()
        for name in sorted(names):
            rel = (Path(root) / name).relative_to(folder).as_posix()
            if rel not in known:
                found.append(rel)
                if len(found) >= limit:
                    return found
    return found


def guard_outputs(outputs: Mapping[str, PathLike | None], inputs: Mapping[str, PathLike | None],
                  *, folders: Mapping[str, PathLike | None] | None = None,
                  force: bool = False) -> None:
    """Refuse, before any work, to write over an input or into a user's folder.

    Parameters
    ----------
    outputs : mapping flag -> file name or None
        The files a command will write, by the option that names them (``"-o"``).
    inputs : mapping flag or name -> file name or None
        The files it reads (``"DESIGN.json"``, ``"--specimen"``); names that are no
        file (``--rig paper``) are harmless.
    folders : mapping flag -> folder or None
        Folders it will write files into.
    force : bool
        Allow writing into a folder that holds files the toolkit did not write (files
        with the names of its outputs are replaced, the others left alone). Inputs are
        protected whatever ``force`` says.

    Raises
    ------
    ValueError
        Naming the output and the input: an output that is an input (the same file
        through any path, symlink or hard link); two outputs that are one file; an
        output folder that holds an input; an output folder with files the toolkit
        did not write (see :data:`FOLDER_MARKER`), unless ``force``.

    Examples
    --------
    >>> guard_outputs({"-o": "new_design.json"}, {"--specimen": "spec.json", "--rig": "paper"})
    """
    folders = dict(folders or {})
    for name, group in (("outputs", outputs), ("inputs", inputs), ("folders", folders)):
        if not isinstance(group, Mapping):
            raise TypeError(f"{name}: expected a mapping of flag -> path, got {group!r}")
    ins = {name: (str(p), _as_path(name, p)) for name, p in inputs.items() if p is not None}
    outs = {flag: (str(p), _as_path(flag, p)) for flag, p in {**outputs, **folders}.items()
            if p is not None}
    seen: dict[Path, str] = {}
    for flag, (shown, out) in outs.items():
        for name, (given, inp) in ins.items():
            if _same_file(out, inp):
                raise ValueError(f"{flag} {shown}: is the input {name} ({given}); refusing to write"
                                 f" over an input")
        key = _resolved(out)
        if key in seen:
            raise ValueError(f"{flag} {shown}: is also the output {seen[key]}; expected different"
                             f" output files")
        seen[key] = flag
    for flag, p in folders.items():
        if p is None:
            continue
        folder = Path(p)
        if not folder.is_dir():
            continue
        root = _resolved(folder)
        for name, (given, inp) in ins.items():
            if root in _resolved(inp).parents:
                raise ValueError(f"{flag} {p}: holds the input {name} ({given}); write the"
                                 f" output to another folder")
        if not force:
            foreign = _foreign_files(folder)
            if foreign:
                shown = ", ".join(foreign[:3]) + (", ..." if len(foreign) > 3 else "")
                raise ValueError(f"{flag} {p}: holds files the toolkit did not write"
                                 f" ({shown}); expected a new or empty folder, or one written by"
                                 f" backstep (--force writes beside them)")


class _NotFinite:
    """A JSON number that is no finite float (NaN, Infinity, 1e400), found after parsing."""

    def __init__(self, token: str) -> None:
        self.token = token


def _parse_float(token: str) -> float | _NotFinite:
    value = float(token)
    return value if math.isfinite(value) else _NotFinite(token)


def _parse_int(token: str) -> int | _NotFinite:
    if len(token.lstrip("-")) > 308:  # beyond the float range (and Python's int parser)
        return _NotFinite(token)
    value = int(token)
    return value if abs(value) < 2**1023 else _NotFinite(token)


class _DuplicateKey(ValueError):
    """A JSON object that names a field twice (``json`` would keep the last silently)."""


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise _DuplicateKey(key)
        out[key] = value
    return out


def _find_date(node: Any, where: str) -> tuple[str, Any] | None:
    """The first TOML date or time in ``node`` (tomllib reads ``1979-05-27`` as one)."""
    if isinstance(node, _dt.date | _dt.time):
        return where, node
    items: Any = node.items() if isinstance(node, dict) else (
        ((f"[{i}]", v) for i, v in enumerate(node)) if isinstance(node, list) else ())
    for key, value in items:
        hit = _find_date(value, f"{where}{key}" if str(key).startswith("[") else
                         (f"{where}.{key}" if where else str(key)))
        if hit:
            return hit
    return None


def _find_not_finite(node: Any, where: str) -> tuple[str, str] | None:
    if isinstance(node, _NotFinite):
        return where, node.token
    items: Any = node.items() if isinstance(node, dict) else (
        ((f"[{i}]", v) for i, v in enumerate(node)) if isinstance(node, list) else ())
    for key, value in items:
        sub = f"{where}{key}" if str(key).startswith("[") else (
            f"{where}.{key}" if where else str(key))
        hit = _find_not_finite(value, sub)
        if hit:
            return hit
    return None


def _read_text(path: Path, what: str) -> str:
    require_regular_file(path, "a file")
    try:
        return path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise ValueError(f"{path}: file not found{what}") from None
    except IsADirectoryError:
        raise ValueError(f"{path}: is a folder, expected a file") from None
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not UTF-8 text (byte 0x{exc.object[exc.start]:02x} at"
                         f" position {exc.start})") from None
    except OSError as exc:
        raise ValueError(f"{path}: cannot read ({exc.strerror})") from None


def load_json(path: PathLike) -> dict[str, Any]:
    """A JSON object from ``path``; ValueError naming the file (and the field) otherwise.

    NaN, Infinity and numbers beyond the float range are refused with the path of the
    field that holds them (``gains.C2``, ``initial_state[1]``).

    Examples
    --------
    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "d.json"
    >>> _ = p.write_text('{"gains": {"C1": 900, "C2": NaN}}')
    >>> load_json(p)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: .../d.json: gains.C2: NaN is not a finite number (expected a number)
    """
    path = _as_path("path", path)
    text = _read_text(path, "")
    if not text.strip():
        raise ValueError(f"{path}: empty file, expected a JSON object")
    try:
        data = json.loads(text, parse_constant=_NotFinite, parse_float=_parse_float,
                          parse_int=_parse_int, object_pairs_hook=_unique_keys)
    except _DuplicateKey as exc:
        raise ValueError(f"{path}: the key {exc.args[0]!r} appears twice in one object; expected"
                         f" each field once") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
    except RecursionError:
        raise ValueError(f"{path}: nested too deeply, expected a design or specimen file") from None
    except ValueError as exc:  # e.g. an integer of more than 4300 digits
        raise ValueError(f"{path}: {exc}") from None
    hit = _find_not_finite(data, "")
    if hit is not None:
        where, token = hit
        shown = token if len(token) <= 24 else token[:24] + "..."
        raise ValueError(f"{path}: {where or 'value'}: {shown} is not a finite number"
                         f" (expected a number)")
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object at the top level")
    return data


def load_rig(spec: PathLike) -> Rig:
    """``"paper"`` for the built-in preset, or a RIG.toml with the sections of Rig.to_dict."""
    if isinstance(spec, str) and spec == "paper":
        return paper_rig()
    path = _as_path("rig", spec)
    text = _read_text(path, " (expected 'paper' or a RIG.toml)")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML ({exc})") from None
    except ValueError as exc:  # Python's integer parser: more than 4300 digits
        raise ValueError(f"{path}: a number with thousands of digits, expected a value like 5.0"
                         f" or 2e-13 ({str(exc).split(':')[0].lower()})") from None
    except RecursionError:
        raise ValueError(f"{path}: nested too deeply, expected a RIG.toml") from None
    date = _find_date(data, "")
    if date is not None:
        raise ValueError(f"{path}: {date[0]}: a date or time ({date[1].isoformat()}), expected a"
                         f" number")
    try:
        return Rig.from_dict(data)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{path}: {exc}") from None


def load_specimen(path: PathLike, rig: Rig | None = None) -> SpecimenModel:
    """A specimen JSON written by ``backstep fit`` (or a design file's ``specimen``)."""
    if rig is not None and not isinstance(rig, Rig):
        raise TypeError(f"rig: expected a backstep.rig.Rig or None, got {rig!r}")
    data = load_json(path)
    if "specimen" in data and isinstance(data["specimen"], dict):
        data = data["specimen"]
    try:
        model = specimen_from_dict(data)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    lo, hi = model.valid_range_m
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"{path}: specimen.valid_range_m must be finite")
    return model
