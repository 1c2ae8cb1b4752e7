"""Building, compiling and calling the PRC solver; warm start and failure detection.

The NLP of `problem.py` is handed to one of several CasADi solver set-ups
(`VARIANTS`, compared by `swarm-companion bench prc`). The default, chosen by that
measurement, is CasADi's SQP method with the qrqp active-set QP solver and the
Gauss-Newton Hessian, generated as C and compiled with gcc into a shared library at
first use. The library is cached under the user cache directory
(~/.cache/swarm-companion/prc/, or $XDG_CACHE_HOME), keyed by a hash of the
formulation, the problem dimensions, the solver options and the CasADi version, so
every later start of any drone loads it in milliseconds. Without a C compiler (or
if compilation fails) the same solver runs uncompiled in CasADi's virtual machine,
slower but identical.

A generated solver reports no statistics, so success is judged from the answer:
finite and inside the box. An SQP stopped at max_iter still returns its last iterate,
a better plan than the previous one: real-time iterations, warm-started every tick.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

from companion.control.prc.problem import Problem

_QUIET_QP = {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False}


def _sqp(qpsol: str, qp_opts: dict, hessian: str, max_iter: int = 4) -> dict:
    """sqpmethod options. Real-time: a few warm-started iterations; the last iterate is used if within bounds."""
    opts: dict = {
        "qpsol": qpsol,
        "qpsol_options": qp_opts,
        "max_iter": max_iter,
        "print_time": False,
        "print_iteration": False,
        "print_header": False,
        "print_status": False,
        "error_on_fail": False,
        "tol_pr": 1e-6,
        "tol_du": 1e-3,
        "max_iter_ls": 4,
        "min_step_size": 1e-8,
    }
    if hessian == "exact":
        opts["convexify_strategy"] = "regularize"
    return opts


@dataclass(frozen=True)
class Variant:
    """One solver set-up: a CasADi plugin with options, which Hessian, compiled or not."""

    name: str
    plugin: str
    hessian: str  # "gn" (Gauss-Newton, our function) or "exact" (CasADi's)
    compiled: str  # "none", "jit" (CasADi compiles the oracle), "codegen" (the whole solver in C, cached)
    opts: dict = field(default_factory=dict, hash=False, compare=False)


_IPOPT = {
    "print_time": False,
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "ipopt.tol": 1e-6,
    "ipopt.max_iter": 100,
    "ipopt.warm_start_init_point": "yes",
    "error_on_fail": False,
}
_JIT = {"jit": True, "compiler": "shell", "jit_options": {"flags": ["-O2"], "verbose": False}}
_QRQP = {**_QUIET_QP, "max_iter": 200}
_OSQP = {"osqp": {"verbose": False, "eps_abs": 1e-6, "eps_rel": 1e-6, "max_iter": 4000}, "error_on_fail": False}
_QPOASES = {"printLevel": "none", "error_on_fail": False, "sparse": False}

VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant("ipopt-exact", "ipopt", "exact", "none", _IPOPT),
        Variant("ipopt-exact-expand", "ipopt", "exact", "none", {**_IPOPT, "expand": True}),
        Variant("ipopt-gn", "ipopt", "gn", "none", _IPOPT),
        Variant("sqp-qrqp-exact", "sqpmethod", "exact", "none", _sqp("qrqp", _QRQP, "exact")),
        Variant("sqp-qrqp-gn", "sqpmethod", "gn", "none", _sqp("qrqp", _QRQP, "gn")),
        Variant("sqp-qrqp-gn-jit", "sqpmethod", "gn", "jit", {**_sqp("qrqp", _QRQP, "gn"), **_JIT}),
        Variant("sqp-osqp-gn", "sqpmethod", "gn", "none", _sqp("osqp", _OSQP, "gn")),
        Variant("sqp-qpoases-gn", "sqpmethod", "gn", "none", _sqp("qpoases", _QPOASES, "gn")),
        Variant("sqp-qrqp-gn-codegen", "sqpmethod", "gn", "codegen", _sqp("qrqp", _QRQP, "gn")),
        Variant("sqp-qrqp-gn-codegen-it8", "sqpmethod", "gn", "codegen", _sqp("qrqp", _QRQP, "gn", max_iter=8)),
        Variant("sqp-qrqp-gn-codegen-it3", "sqpmethod", "gn", "codegen", _sqp("qrqp", _QRQP, "gn", max_iter=3)),
    )
}
DEFAULT_VARIANT = "sqp-qrqp-gn-codegen"


def cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "swarm-companion" / "prc"


def _nlpsol(problem: Problem, variant: Variant, name: str) -> ca.Function:
    opts = dict(variant.opts)
    if variant.hessian == "gn":
        hess = problem.gn_hessian
        if variant.plugin == "ipopt":  # IPOPT takes the upper triangle
            args = [ca.MX.sym(n, hess.sparsity_in(i)) for i, n in enumerate(hess.name_in())]
            hess = ca.Function("nlp_hess_l", args, [ca.triu(hess(*args))], hess.name_in(), ["triu_hess_gamma_x_x"])
        opts["hess_lag"] = hess
    nlp = {"x": problem.x, "p": problem.p, "f": problem.f, "g": problem.g}
    return ca.nlpsol(name, variant.plugin, nlp, opts)


def _cost_function(problem: Problem) -> ca.Function:
    """(x, p) -> J: picks the solver's start among candidates, so it is compiled with the solver."""
    return ca.Function("prc_cost", [problem.x, problem.p], [problem.f], ["u", "p"], ["J"])


def _key(problem: Problem, variant: Variant) -> str:
    text = repr(
        ("solver+cost-v2", problem.dims.key, variant.name, sorted(variant.opts.items(), key=str), ca.__version__)  # type: ignore[attr-defined]  # casadi's stubs omit it
    )
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _compile(problem: Problem, variant: Variant, directory: Path) -> Path:
    """Generate C for the whole solver and its cost and build a shared library in `directory` (atomic rename)."""
    key = _key(problem, variant)
    lib = directory / f"prc_{key}.so"
    if lib.exists():
        return lib
    cc = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")
    if cc is None:
        raise RuntimeError("no C compiler")
    directory.mkdir(parents=True, exist_ok=True)
    fn = _nlpsol(problem, variant, "prc_solver")
    with tempfile.TemporaryDirectory(dir=directory) as tmp:
        src = Path(tmp) / "prc_solver.c"
        cg = ca.CodeGenerator("prc_solver.c", {"with_header": False})
        cg.add(fn)
        cg.add(_cost_function(problem))
        cg.generate(str(Path(tmp)) + os.sep)
        out = Path(tmp) / "prc_solver.so"
        subprocess.run(
            [cc, "-O2", "-fPIC", "-shared", str(src), "-o", str(out), "-lm"],
            check=True,
            capture_output=True,
            timeout=600,
        )
        os.replace(out, lib)  # another process may race us: the rename is atomic, either copy works
    return lib


def make_solver_function(
    problem: Problem, variant: Variant, directory: Path | None = None
) -> tuple[ca.Function, ca.Function, str]:
    """The solver (x0, p, lbx, ubx, lam_x0 -> x, lam_x, f), the cost (u, p -> J), and how they run.

    The tag is "codegen" when the compiled library loaded, else "casadi-vm" (uncompiled
    fallback) or the variant's own mode.
    """
    if variant.compiled == "codegen":
        try:
            lib = str(_compile(problem, variant, directory or cache_dir()))
            return ca.external("prc_solver", lib), ca.external("prc_cost", lib), "codegen"
        except Exception:  # no compiler, a read-only cache, a failed build: run uncompiled
            return _nlpsol(problem, variant, "prc_solver"), _cost_function(problem).expand(), "casadi-vm"
    return _nlpsol(problem, variant, "prc_solver"), _cost_function(problem).expand(), variant.compiled


class BufferedCall:
    """A CasADi Function called through preallocated numpy buffers.

    The plain Python call converts every argument and result to a DM and costs
    ~0.13 ms even for an empty function, more than the compiled cost itself (~0.02 ms);
    through `Function.buffer` the call is the C evaluation alone. Inputs keep their last
    value until set again; results are copied out.
    """

    def __init__(self, fn: ca.Function) -> None:
        self.fn = fn
        self._lock = threading.Lock()
        self._args = {n: np.zeros(fn.nnz_in(i)) for i, n in enumerate(fn.name_in())}
        self._res = {n: np.zeros(fn.nnz_out(i)) for i, n in enumerate(fn.name_out())}
        self._buf, self._trigger = fn.buffer()
        for i, a in enumerate(self._args.values()):  # .data: the array's memoryview
            self._buf.set_arg(i, a.data)  # type: ignore[call-arg]  # stubs list C++'s size; SWIG reads the view's
        for i, r in enumerate(self._res.values()):
            self._buf.set_res(i, r.data)  # type: ignore[call-arg]  # stubs list C++'s size; SWIG reads the view's

    def __call__(self, **args: np.ndarray | float) -> dict[str, np.ndarray]:
        with self._lock:
            for name, value in args.items():
                self._args[name][:] = value
            self._trigger()
            return {n: r.copy() for n, r in self._res.items()}


_CALLS: dict[tuple, tuple[BufferedCall, BufferedCall, str]] = {}


def _shared_calls(problem: Problem, variant: Variant, directory: Path | None) -> tuple[BufferedCall, BufferedCall, str]:
    """Solver and cost calls, one pair per problem size and variant per process, shared by every PrcSolver.

    A generated function checks its working memory out of a fixed pool, and a buffer
    holds its checkout for good: one buffer per drone overran the pool (a segfault with
    five drones in one process). Callers set every input on every call, so sharing is safe.
    """
    key = (problem.dims, variant.name, directory)
    if key not in _CALLS:
        fn, cost, mode = make_solver_function(problem, variant, directory)
        _CALLS[key] = (BufferedCall(fn), BufferedCall(cost), mode)
    return _CALLS[key]


@dataclass
class SolveResult:
    u: np.ndarray  # (2, P) accelerations
    ok: bool
    why: str  # "ok", or what was wrong with the answer
    solve_time_s: float  # wall clock
    cost: float
    cpu_time_s: float = 0.0  # this thread's CPU time: the solve's own work, whatever else the machine runs


class PrcSolver:
    """One drone's solver instance: bounds, warm start, and the answer's check."""

    def __init__(self, problem: Problem, variant: str = DEFAULT_VARIANT, directory: Path | None = None) -> None:
        if variant not in VARIANTS:
            raise ValueError(f"unknown PRC solver {variant!r}; allowed: {', '.join(VARIANTS)}")
        self.problem = problem
        self.variant = VARIANTS[variant]
        self.fn, self._cost_call, self.mode = _shared_calls(problem, self.variant, directory)
        self.box_scale = 1.0  # the box is +-box_scale * u_max (tests set it < 0 to force an infeasible solve)

    def _box(self, pvec: np.ndarray) -> float:
        box = self.box_scale * float(pvec[self.problem.layout.slices["u_max"][0]][0])
        if not box >= 0.0:
            raise RuntimeError("empty box: lbx > ubx")
        return box

    def _cost(self, x: np.ndarray, pvec: np.ndarray) -> float:
        return float(self._cost_call(u=x, p=pvec)["J"][0])

    def start(self, pvec: np.ndarray, u_guess: np.ndarray) -> tuple[np.ndarray, float]:
        """The cheapest of the candidate starts `u_guess` ((2, P) or (K, 2, P)), clipped to the box, and its cost.

        A few warm-started SQP iterations only refine the basin they start in: from the
        previous plan alone a drone kept a plan that turned back at a gap's mouth (cost 57)
        where flying on through cost 9. So the caller offers several starts (the shifted
        plan, chase the reference, cruise, hold, brake) and one cost evaluation each picks.
        """
        P, box = self.problem.dims.horizon, self._box(pvec)
        starts = np.clip(np.asarray(u_guess, dtype=float).reshape(-1, 2, P), -box, box)
        costs = np.array([self._cost(u.T.ravel(), pvec) for u in starts])
        best = int(np.argmin(np.where(np.isfinite(costs), costs, np.inf)))
        return starts[best], float(costs[best])

    def solve(self, pvec: np.ndarray, u_guess: np.ndarray) -> SolveResult:
        """Solve from the best of the candidate starts (`start`); an answer worse than its start is not kept."""
        P = self.problem.dims.horizon
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            if not np.all(np.isfinite(pvec)):
                raise RuntimeError("non-finite parameters")
            box = self._box(pvec)
            u0, f0 = self.start(pvec, u_guess)
            x0 = u0.T.ravel()
            # no multipliers carried over: the previous tick's belong to an unshifted plan (or another
            # start), and qrqp repairing that stale active set set the p99 (4.2 ms, against 3.2 from none)
            out = self.fn(x0=x0, p=pvec, lbx=-box, ubx=box, lam_x0=0.0)
        except RuntimeError as exc:  # CasADi refuses NaN inputs, a QP blows up, ...
            return SolveResult(np.zeros((2, P)), False, f"error: {str(exc).splitlines()[0][:60]}", 0.0, np.nan)
        dt, cpu = time.perf_counter() - t0, time.thread_time() - c0
        x = np.asarray(out["x"]).ravel()
        f = float(out["f"][0])
        if not (np.all(np.isfinite(x)) and np.isfinite(f)):
            return SolveResult(x.reshape(P, 2).T, False, "non-finite", dt, f, cpu)
        if np.any(np.abs(x) > box * 1.01 + 1e-6):
            # qrqp's last step of an unfinished SQP can leave the box by a little: clip it back
            x = np.clip(x, -box, box)
            f = self._cost(x, pvec)
        if not f <= f0:  # an unfinished SQP can end worse than it began: keep the start, re-solved next tick
            if not np.isfinite(f0):
                return SolveResult(x.reshape(P, 2).T, False, "infeasible", dt, f, cpu)
            x, f = x0, f0
        return SolveResult(x.reshape(P, 2).T, True, "ok", dt, f, cpu)
