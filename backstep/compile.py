"""Compile a CasADi Function to a shared library once, and reuse it (content-hashed cache).

CasADi's virtual machine runs the closed-loop rollout about 4x slower than compiled
code (see ``bench/``). The generated C is hashed, so an unchanged graph compiles once
per machine; the cache lives in ``$XDG_CACHE_HOME/backstep`` (default
``~/.cache/backstep``) and can be deleted at any time.
"""

from __future__ import annotations

import concurrent.futures
import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

__all__ = ["compiled", "compiled_map", "cache_dir", "shared_library", "BufferedFunction",
           "map_columns", "compile_many"]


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


def compiled_map(f: ca.Function, n: int, *, flags: tuple[str, ...] = ("-O2",)) -> ca.Function:
    """``f.map(n)`` compiled (cached per Function object, n and flags)."""
    key = (id(f), ("map", str(n), *flags))
    if key not in _LOADED:
        _LOADED[key] = (f, compiled(f.map(n), flags=flags))
    return _LOADED[key][1]


def is_compiled(f: ca.Function, n: int | None = None, flags: tuple[str, ...] = ("-O2",)) -> bool:
    """Whether :func:`compiled` (or :func:`compiled_map` with ``n``) has ``f`` loaded."""
    key = (id(f), ("map", str(n), *flags)) if n is not None else (id(f), flags)
    return key in _LOADED


def compile_many(functions: Sequence[ca.Function], maps: Sequence[tuple[ca.Function, int]] = (),
                 *, flags: tuple[str, ...] = ("-O2",), workers: int | None = None,
                 flags_for: Callable[[ca.Function], tuple[str, ...]] | None = None) -> None:
    """Compile several Functions (and ``f.map(n)`` of others) at once, gcc in parallel.

    Afterwards :func:`compiled` and :func:`compiled_map` (with the same ``flags``) find
    them loaded. ``flags_for`` may choose other gcc flags for some of them (the cache
    then holds them under those). Generating the C is serial (CasADi); the compilers run
    on every core (``workers``, default all).
    """
    jobs: list[tuple[tuple[int, tuple[str, ...]], ca.Function, ca.Function, tuple[str, ...]]] = []
    for f in functions:
        if (id(f), flags) not in _LOADED:
            jobs.append(((id(f), flags), f, f, flags_for(f) if flags_for else flags))
    for f, n in maps:
        key = (id(f), ("map", str(n), *flags))
        if key not in _LOADED:
            jobs.append((key, f, f.map(n), flags_for(f) if flags_for else flags))
    if not jobs:
        return
    with tempfile.TemporaryDirectory() as tmp:
        sources = []
        for i, (_, _, g, _) in enumerate(jobs):
            folder = Path(tmp) / str(i)
            folder.mkdir()
            cg = ca.CodeGenerator(f"{g.name()}.c", {"with_header": False})
            cg.add(g)
            cg.generate(str(folder) + "/")
            sources.append(folder / f"{g.name()}.c")
        with concurrent.futures.ThreadPoolExecutor(max_workers=workers or os.cpu_count() or 1
                                                   ) as pool:
            libs = list(pool.map(lambda a: shared_library(a[0], a[1][2].name(), a[1][3]),
                                 zip(sources, jobs, strict=True)))
    for (key, f, g, _), so in zip(jobs, libs, strict=True):
        loaded = g if so is None else ca.external(g.name(), str(so))
        if len(key[1]) > 1 and key[1][0] == "map":
            _LOADED[(id(g), flags)] = (g, loaded)
        _LOADED[key] = (f, loaded)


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


class BufferedFunction:
    """Call a Function on preallocated numpy arrays, without DM conversion.

    Every array must be float64 and laid out as CasADi stores the input or output
    (column-major: a C-contiguous vector, or a Fortran-ordered matrix or a contiguous
    column slice of one). Its shape is checked against the Function's at each call.
    A non-zero return code of the evaluation raises ``RuntimeError``.
    """

    def __init__(self, f: ca.Function):
        self.function = f
        self._buf, self._eval = f.buffer()
        self._shapes_in = [(f.size1_in(i), f.size2_in(i)) for i in range(f.n_in())]
        self._shapes_out = [(f.size1_out(i), f.size2_out(i)) for i in range(f.n_out())]
        for i in range(f.n_in()):
            if not f.sparsity_in(i).is_dense():
                raise ValueError(f"{f.name()}: input {f.name_in(i)} is sparse")
        for i in range(f.n_out()):
            if not f.sparsity_out(i).is_dense():
                raise ValueError(f"{f.name()}: output {f.name_out(i)} is sparse")

    @staticmethod
    def _view(a: np.ndarray, shape: tuple[int, int], what: str) -> memoryview:
        if a.dtype != np.float64:
            raise TypeError(f"{what}: expected float64, got {a.dtype}")
        if a.size != shape[0] * shape[1] or (a.ndim == 2 and a.shape != shape):
            raise ValueError(f"{what}: expected shape {shape}, got {a.shape}")
        if a.ndim == 2 and not a.flags.f_contiguous:
            raise ValueError(f"{what}: expected a column-major (Fortran-ordered) array")
        if a.ndim <= 1 and not a.flags.c_contiguous:
            raise ValueError(f"{what}: expected a contiguous vector")
        flat: Any = a.reshape(-1, order="F") if a.ndim == 2 else a
        return memoryview(flat)

    def __call__(self, args: list[np.ndarray], outs: list[np.ndarray]) -> None:
        f = self.function
        if len(args) != f.n_in() or len(outs) != f.n_out():
            raise ValueError(f"{f.name()}: expected {f.n_in()} inputs and {f.n_out()} outputs")
        for i, a in enumerate(args):
            self._buf.set_arg(i, self._view(a, self._shapes_in[i], f"{f.name()} {f.name_in(i)}"))
        for i, r in enumerate(outs):
            self._buf.set_res(i, self._view(r, self._shapes_out[i], f"{f.name()} {f.name_out(i)}"))
        self._eval()
        if self._buf.ret() != 0:
            raise RuntimeError(f"{f.name()}: evaluation failed (return code {self._buf.ret()})")


_BUFFERED: dict[tuple[int, int, tuple[str, ...]], BufferedFunction] = {}


def map_columns(f: ca.Function, *args: np.ndarray, flags: tuple[str, ...] = ("-O2",)
                ) -> list[np.ndarray]:
    """``f`` evaluated column by column (compiled ``map``, buffered, no DM conversion).

    Each argument is a matrix with one column per point (N columns), or a single column
    repeated for every point. Returns one Fortran-ordered array (rows, N) per output.
    """
    cols = [np.atleast_2d(np.asarray(a, dtype=float).T).T if np.ndim(a) <= 1 else
            np.asarray(a, dtype=float) for a in args]
    n = max(c.shape[1] for c in cols)
    full = [np.asfortranarray(np.broadcast_to(c, (c.shape[0], n)) if c.shape[1] == 1 else c)
            for c in cols]
    key = (id(f), n, flags)
    if key not in _BUFFERED:
        _BUFFERED[key] = BufferedFunction(compiled_map(f, n, flags=flags))
    call = _BUFFERED[key]
    mapped = call.function
    outs = [np.zeros((mapped.size1_out(i), mapped.size2_out(i)), order="F")
            for i in range(mapped.n_out())]
    call(full, outs)
    return outs
