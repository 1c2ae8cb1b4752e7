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
        Variant("ipopt-exact-jit", "ipopt", "exact", "jit", {**_IPOPT, **_JIT}),
        Variant("ipopt-gn", "ipopt", "gn", "none", _IPOPT),
        Variant("sqp-qrqp-exact", "sqpmethod", "exact", "none", _sqp("qrqp", _QRQP, "exact")),
        Variant("sqp-qrqp-gn", "sqpmethod", "gn", "none", _sqp("qrqp", _QRQP, "gn")),
        Variant("sqp-qrqp-gn-jit", "sqpmethod", "gn", "jit", {**_sqp("qrqp", _QRQP, "gn"), **_JIT}),
        Variant("sqp-osqp-gn", "sqpmethod", "gn", "none", _sqp("osqp", _OSQP, "gn")),
        Variant("sqp-qpoases-gn", "sqpmethod", "gn", "none", _sqp("qpoases", _QPOASES, "gn")),
        Variant("sqp-qrqp-gn-codegen", "sqpmethod", "gn", "codegen", _sqp("qrqp", _QRQP, "gn")),
        Variant("sqp-qrqp-gn-codegen-it8", "sqpmethod", "gn", "codegen", _sqp("qrqp", _QRQP, "gn", max_iter=8)),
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


def _key(problem: Problem, variant: Variant) -> str:
    text = repr((problem.dims.key, variant.name, sorted(variant.opts.items(), key=str), ca.__version__))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _compile(problem: Problem, variant: Variant, directory: Path) -> Path:
    """Generate C for the whole solver and build a shared library in `directory` (atomic rename)."""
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


def make_solver_function(problem: Problem, variant: Variant, directory: Path | None = None) -> tuple[ca.Function, str]:
    """The solver as a CasADi Function (x0, p, lbg, ubg, lam_g0 -> x, lam_g, f, g) and how it runs.

    The returned tag is "codegen" when the compiled library loaded, else "casadi-vm"
    (uncompiled fallback) or the variant's own mode.
    """
    if variant.compiled == "codegen":
        try:
            lib = _compile(problem, variant, directory or cache_dir())
            return ca.external("prc_solver", str(lib)), "codegen"
        except Exception:  # no compiler, a read-only cache, a failed build: run uncompiled
            return _nlpsol(problem, variant, "prc_solver"), "casadi-vm"
    return _nlpsol(problem, variant, "prc_solver"), variant.compiled


@dataclass
class SolveResult:
    u: np.ndarray  # (2, P) accelerations
    ok: bool
    why: str  # "ok", or what was wrong with the answer
    solve_time_s: float
    cost: float


class PrcSolver:
    """One drone's solver instance: bounds, warm start, and the answer's check."""

    def __init__(self, problem: Problem, variant: str = DEFAULT_VARIANT, directory: Path | None = None) -> None:
        if variant not in VARIANTS:
            raise ValueError(f"unknown PRC solver {variant!r}; allowed: {', '.join(VARIANTS)}")
        self.problem = problem
        self.variant = VARIANTS[variant]
        self.fn, self.mode = make_solver_function(problem, self.variant, directory)
        self._cost = ca.Function("prc_cost", [problem.x, problem.p], [problem.f]).expand()
        self.box_scale = 1.0  # the box is +-box_scale * u_max (tests set it < 0 to force an infeasible solve)
        self._lam_x = np.zeros(2 * problem.dims.horizon)

    def solve(self, pvec: np.ndarray, u_guess: np.ndarray) -> SolveResult:
        """Solve from the cheapest of the candidate starts `u_guess` ((2, P) or (K, 2, P)).

        A few warm-started SQP iterations only refine the basin they start in: from the
        previous plan alone a drone kept a plan that turned back at a gap's mouth (cost 57)
        where flying on through cost 9. So the caller offers several starts (the shifted
        plan, cruise, hold, brake), the cheapest by one cost evaluation each is solved
        from, and the answer is kept only if it is no worse than that start.
        """
        P = self.problem.dims.horizon
        t0 = time.perf_counter()
        try:
            box = self.box_scale * float(pvec[self.problem.layout.slices["u_max"][0]][0])
            if not box >= 0.0:
                raise RuntimeError("empty box: lbx > ubx")
            starts = np.clip(np.asarray(u_guess, dtype=float).reshape(-1, 2, P), -box, box)
            costs = [float(self._cost(u.T.ravel(), pvec)) for u in starts]
            best = int(np.argmin(np.where(np.isfinite(costs), costs, np.inf)))
            x0, f0 = starts[best].T.ravel(), costs[best]
            out = self.fn(x0=x0, p=pvec, lbx=-box, ubx=box, lam_x0=self._lam_x)
        except RuntimeError as exc:  # CasADi refuses NaN inputs, a QP blows up, ...
            return SolveResult(np.zeros((2, P)), False, f"error: {str(exc).splitlines()[0][:60]}", 0.0, np.nan)
        dt = time.perf_counter() - t0
        x = np.asarray(out["x"]).ravel()
        f = float(out["f"])
        if not (np.all(np.isfinite(x)) and np.isfinite(f)):
            self.reset()
            return SolveResult(x.reshape(P, 2).T, False, "non-finite", dt, f)
        if np.any(np.abs(x) > box * 1.01 + 1e-6):
            # qrqp's last step of an unfinished SQP can leave the box by a little: clip it back
            x = np.clip(x, -box, box)
            f = float(self._cost(x, pvec))
        if not f <= f0:  # an unfinished SQP can end worse than it began: keep the start, re-solved next tick
            if not np.isfinite(f0):
                return SolveResult(x.reshape(P, 2).T, False, "infeasible", dt, f)
            x, f = x0, f0
        lam = np.asarray(out["lam_x"]).ravel()
        self._lam_x = np.where(np.isfinite(lam), lam, 0.0)
        return SolveResult(x.reshape(P, 2).T, True, "ok", dt, f)

    def reset(self) -> None:
        self._lam_x[:] = 0.0
