"""The OCP's solver generated to C: FATROP as a shared library, built once and cached.

Owns the C builds of the planner:

- where compiled libraries are cached (:func:`cache_dir`: ``$SEASERVO_CACHE_DIR``, else
  ``$XDG_CACHE_HOME/seaservo/ocp``, default ``~/.cache/seaservo/ocp``; never inside the
  repository) and which compiler builds them (:func:`compiler`: ``$SEASERVO_CC``, default
  ``gcc``);
- :func:`build_library`: compile one C file to a shared library cached under the hash of
  the source, the compiler, its flags and a tag (the solver, the CasADi version). A cached
  library is loaded as it is; a change to any of them builds a new one. Used by the JIT
  build of the NLP functions (``mpc.jit``, ``services.planner.ocp``) and by
  :func:`generated_solver`;
- :class:`GeneratedSolver` (``mpc.codegen``): the whole FATROP solver of the OCP generated to
  C by CasADi (``Function.generate``: the NLP's functions, their derivatives and the calls
  into FATROP, with every solver option baked in), compiled with the system C compiler
  against the libfatrop and libblasfeo of the CasADi wheel, and called through ctypes on
  buffers allocated once: no CasADi and no argument conversion in the call. The cache key
  is the generated source, which is the OCP's serialized function and options, plus the
  compiler, its flags and the CasADi version.

Any failure (no compiler, a compile error, an unwritable cache, a solver CasADi cannot
generate) is logged as a warning and gives None: the caller keeps the CasADi solver.
Figures: docs/performance.md ("FATROP generated to C"). Nothing here runs at import time.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import logging
import os
import subprocess
import tempfile
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np
import numpy.typing as npt

__all__ = [
    "GeneratedResult",
    "GeneratedSolver",
    "build_library",
    "cache_dir",
    "compiler",
    "generated_solver",
]

log = logging.getLogger("seaservo.planner.codegen")

FloatArray = npt.NDArray[np.float64]

#: Flags of the generated solver's build. The generated code keeps one memory slot per
#: solver instance (CASADI_MAX_NUM_THREADS): 64 OcpSolvers of one OCP can share a library
#: (a 65th falls back to CasADi's solver).
CODEGEN_FLAGS = ("-O2", "-fPIC", "-shared", "-DCASADI_MAX_NUM_THREADS=64")

#: CasADi's UnifiedReturnStatus, by value (the generated FATROP code reports the number).
_UNIFIED = {
    0: "SOLVER_RET_SUCCESS",
    1: "SOLVER_RET_UNKNOWN",
    2: "SOLVER_RET_LIMITED",
    3: "SOLVER_RET_NAN",
    4: "SOLVER_RET_INFEASIBLE",
    5: "SOLVER_RET_EXCEPTION",
}

#: Appended to the generated source: reads the last solve's outcome from the solver memory
#: (the generated entry point returns 0 whether FATROP converged or not).
_STATS_C = """

CASADI_SYMBOL_EXPORT int seaservo_ocp_stats(int mem, int* out) {
  struct casadi_fatrop_data* d = &casadi_f0_mem[mem];
  out[0] = d->success;
  out[1] = d->return_status;
  out[2] = d->stats.iterations_count;
  out[3] = d->unified_return_status;
  return 0;
}
"""

#: one lock per loaded library: the generated code keeps static blocks across instances
_LIB_LOCKS: dict[str, threading.Lock] = {}
_LIB_LOCKS_GUARD = threading.Lock()


def cache_dir() -> Path:
    """Return the directory that holds compiled OCP libraries (created if missing).

    ``$SEASERVO_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/seaservo/ocp`` (default
    ``~/.cache/seaservo/ocp``); never inside the repository.
    """
    env = os.environ.get("SEASERVO_CACHE_DIR")
    if env:
        base = Path(env)
    else:
        xdg = os.environ.get("XDG_CACHE_HOME")
        base = (Path(xdg) if xdg else Path.home() / ".cache") / "seaservo" / "ocp"
    base.mkdir(parents=True, exist_ok=True)
    return base


def compiler() -> str:
    """Return the C compiler command of the OCP builds (``$SEASERVO_CC``, default gcc)."""
    return os.environ.get("SEASERVO_CC", "gcc")


def build_library(
    c_file: Path, name: str, tag: str, flags: Sequence[str], libs: Sequence[str] = ("-lm",)
) -> Path:
    """Return the shared library compiled from ``c_file``, from the cache when present.

    The library is ``cache_dir() / f"{name}_{key}.so"`` where ``key`` hashes the source,
    the compiler, ``flags``, ``libs`` and ``tag``; it is written atomically, so that
    concurrent builders never load half a file. Raises RuntimeError when the compiler
    fails or is missing, OSError when the cache is not writable.
    """
    cc = compiler()
    source = c_file.read_bytes()
    words = (cc, *flags, *libs, tag)
    key = hashlib.sha256(source + "\0".join(words).encode()).hexdigest()[:20]
    cache = cache_dir()
    so_file = cache / f"{name}_{key}.so"
    if so_file.exists():
        return so_file
    with tempfile.TemporaryDirectory(dir=cache) as tmp:
        tmp_so = Path(tmp) / f"{name}.so"
        try:
            proc = subprocess.run(
                [cc, *flags, str(c_file), "-o", str(tmp_so), *libs],
                capture_output=True,
                text=True,
                timeout=600,
                check=False,
            )
        except OSError as exc:  # no such compiler
            raise RuntimeError(f"cannot run the C compiler {cc!r}: {exc}") from exc
        if proc.returncode != 0:
            raise RuntimeError(f"{cc} failed: {proc.stderr.strip()[:500]}")
        os.replace(tmp_so, so_file)
    return so_file


@dataclass(frozen=True)
class GeneratedResult:
    """One solve of a :class:`GeneratedSolver`: ``x`` the decision vector, ``g`` the
    constraint values at ``x``, ``f`` the objective (the OCP's cost units), ``success``
    (FATROP converged), ``status`` the solver's words in the form the CasADi path uses,
    ``iterations``."""

    x: FloatArray
    g: FloatArray
    f: float
    success: bool
    status: str
    iterations: int


_DP = ctypes.POINTER(ctypes.c_double)
_LL = ctypes.c_longlong


class GeneratedSolver:
    """A FATROP solver generated to C and loaded from ``library`` (see the module docstring).

    ``nx``, ``ng``, ``n_p``: the sizes of the decision vector, the constraints and the
    parameter vector; ``lbx``, ``ubx``, ``lbg``, ``ubg`` the fixed bounds, copied into
    buffers once. Raises RuntimeError when the library has no free memory slot.
    """

    def __init__(
        self,
        library: Path,
        name: str,
        nx: int,
        ng: int,
        n_p: int,
        bounds: tuple[FloatArray, FloatArray, FloatArray, FloatArray],
    ) -> None:
        self.library = library
        lib = ctypes.CDLL(str(library))
        self._lib = lib
        self._fn = getattr(lib, name)
        self._fn.restype = ctypes.c_int
        self._stats_fn = lib.seaservo_ocp_stats
        self._release = getattr(lib, f"{name}_release")
        getattr(lib, f"{name}_incref")()
        sizes = [_LL() for _ in range(4)]
        getattr(lib, f"{name}_work")(*[ctypes.byref(s) for s in sizes])
        n_arg, n_res, n_iw, n_w = (s.value for s in sizes)
        mem = getattr(lib, f"{name}_checkout")()
        if mem < 0:
            raise RuntimeError(f"{library.name}: no free solver memory")
        self._mem = int(mem)
        with _LIB_LOCKS_GUARD:
            self._lock = _LIB_LOCKS.setdefault(str(library), threading.Lock())
        self._x0 = np.zeros(nx)
        self._p = np.zeros(n_p)
        self._bounds = [np.ascontiguousarray(b, dtype=np.float64).copy() for b in bounds]
        self._x = np.zeros(nx)
        self._f = np.zeros(1)
        self._g = np.zeros(ng)
        self._arg = (_DP * n_arg)()
        self._res = (_DP * n_res)()
        for i, buf in enumerate([self._x0, self._p, *self._bounds]):
            self._arg[i] = buf.ctypes.data_as(_DP)
        for i, buf in enumerate([self._x, self._f, self._g]):
            self._res[i] = buf.ctypes.data_as(_DP)
        self._iw = (_LL * max(1, n_iw))()
        self._w = (ctypes.c_double * max(1, n_w))()
        self._stats = (ctypes.c_int * 4)()

    def solve(self, x0: FloatArray, p: FloatArray) -> GeneratedResult:
        """Solve from the initial guess ``x0`` (the decision vector) with parameters ``p``;
        return the :class:`GeneratedResult`. Raises RuntimeError when the generated code
        reports an error (not for a solve that did not converge: see ``success``)."""
        with self._lock:
            self._x0[:] = x0
            self._p[:] = p
            rc = self._fn(self._arg, self._res, self._iw, self._w, self._mem)
            self._stats_fn(self._mem, self._stats)
            success, flag, iters, unified = self._stats
            x, g, f = self._x.copy(), self._g.copy(), float(self._f[0])
        if rc != 0:
            raise RuntimeError(f"the generated solver returned {rc}")
        status = (
            "Solve_Succeeded"
            if success
            else f"{_UNIFIED.get(unified, 'SOLVER_RET_UNKNOWN')} (fatrop flag {flag})"
        )
        return GeneratedResult(x, g, f, bool(success), status, iters)

    def __del__(self) -> None:
        mem = getattr(self, "_mem", None)
        if mem is not None:
            with contextlib.suppress(Exception):  # the interpreter may be shutting down
                self._release(mem)


def generated_solver(
    solver: ca.Function,
    plugin: str,
    bounds: tuple[FloatArray, FloatArray, FloatArray, FloatArray],
    n_p: int,
) -> GeneratedSolver | None:
    """Return ``solver`` (a CasADi nlpsol of ``plugin``) generated to C, compiled (or taken
    from the cache) and loaded, with the fixed ``bounds`` (lbx, ubx, lbg, ubg) and ``n_p``
    parameters; None, with a warning, when that is not possible (the caller keeps
    ``solver``): a plugin other than FATROP, no compiler, a compile error, an unwritable
    cache."""
    if plugin != "fatrop":
        log.warning("mpc.codegen: only the FATROP solver is generated to C, not %s", plugin)
        return None
    name = solver.name()  # the C entry point is named after the Function
    try:
        include = Path(ca.__file__).parent / "include"
        libdir = include.parent
        flags = (*CODEGEN_FLAGS, f"-I{include}")
        libs = (f"-L{libdir}", "-lfatrop", "-lblasfeo", f"-Wl,-rpath,{libdir}", "-lm")
        with tempfile.TemporaryDirectory(dir=cache_dir()) as tmp:
            gen = ca.CodeGenerator(f"{name}_gen.c", {"with_header": False})
            gen.add(solver)
            c_file = Path(gen.generate(tmp + os.sep))
            c_file.write_text(c_file.read_text() + _STATS_C)
            tag = f"fatrop {ca.CasadiMeta.version()}"
            library = build_library(c_file, f"{name}_fatrop", tag, flags, libs)
        nx, ng = int(solver.size1_in("x0")), int(solver.size1_in("lbg"))
        return GeneratedSolver(library, name, nx, ng, n_p, bounds)
    except Exception as exc:  # no compiler, compile error, unwritable cache: keep CasADi's
        log.warning("mpc.codegen: the generated solver is not available (%s); using CasADi's", exc)
        return None
