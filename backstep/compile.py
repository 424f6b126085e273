"""Compile a CasADi Function to a shared library once, and reuse it (content-hashed cache).

CasADi's virtual machine runs the closed-loop rollout about 4x slower than compiled
code (see ``bench/``). The generated C is hashed, so an unchanged graph compiles once
per machine; the cache lives in ``$XDG_CACHE_HOME/backstep`` (default
``~/.cache/backstep``) and can be deleted at any time.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import casadi as ca

__all__ = ["compiled", "compiled_map", "cache_dir", "shared_library"]


def cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    path = Path(base) / "backstep" / f"casadi-{ca.__version__}"
    path.mkdir(parents=True, exist_ok=True)
    return path


_LOADED: dict[tuple[int, tuple[str, ...]], tuple[ca.Function, ca.Function]] = {}


def compiled(f: ca.Function, *, flags: tuple[str, ...] = ("-O2",)) -> ca.Function:
    """``f`` as compiled C loaded with ``casadi.external``, or ``f`` itself without gcc.

    The result has the same name, inputs and outputs (and derivatives are not
    needed of it: use it for evaluation only). Within a process the loaded library is
    kept for the Function object (which the cache keeps alive, so its id is not reused).
    """
    key = (id(f), flags)
    if key in _LOADED:
        return _LOADED[key][1]
    out = _compile(f, flags)
    _LOADED[key] = (f, out)
    return out


def compiled_map(f: ca.Function, n: int) -> ca.Function:
    """``f.map(n)`` compiled (cached per Function object and n)."""
    key = (id(f), ("map", str(n)))
    if key not in _LOADED:
        _LOADED[key] = (f, compiled(f.map(n)))
    return _LOADED[key][1]


def shared_library(source: Path, name: str, flags: tuple[str, ...]) -> Path | None:
    """Compile a C file into the cache (keyed by its content and flags); None without gcc
    or when gcc fails (a warning says why)."""
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        warnings.warn("no C compiler found: running in CasADi's virtual machine", stacklevel=3)
        return None
    key = hashlib.sha256(source.read_bytes() + " ".join(flags).encode()).hexdigest()[:20]
    so = cache_dir() / f"{name}_{key}.so"
    if so.exists():
        return so
    with tempfile.TemporaryDirectory() as tmp:
        tmp_so = Path(tmp) / "out.so"
        proc = subprocess.run([cc, *flags, "-shared", "-fPIC", str(source), "-o", str(tmp_so),
                               "-lm"], capture_output=True, text=True)
        if proc.returncode != 0:
            warnings.warn(f"compiling {name} failed, using the VM: {proc.stderr[:500]}",
                          stacklevel=3)
            return None
        # Atomic publish: concurrent processes never load a half-written library.
        partial = so.with_suffix(f".{os.getpid()}.tmp")
        shutil.copyfile(tmp_so, partial)
        os.replace(partial, so)
    return so


def _compile(f: ca.Function, flags: tuple[str, ...]) -> ca.Function:
    with tempfile.TemporaryDirectory() as tmp:
        cg = ca.CodeGenerator(f"{f.name()}.c", {"with_header": False})
        cg.add(f)
        cg.generate(tmp + "/")
        so = shared_library(Path(tmp) / f"{f.name()}.c", f.name(), flags)
    return f if so is None else ca.external(f.name(), str(so))
