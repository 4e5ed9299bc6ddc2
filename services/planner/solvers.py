"""Solver back-ends of the NMPC planner (services/planner/nmpc.py).

- ``compiled_library``: C code of CasADi functions compiled once into a shared library and
  cached by a hash of the generated source (the source is a function of the whole problem:
  horizon, weights, obstacles, limits), so a second planner of the same problem, in this
  process or a later one, loads the library without calling the compiler. Built at
  construction only, never inside a timed step.
- ``RtiStep``: one Gauss-Newton SQP step of the stage-structured NLP with the OCP-structured
  QP solver HPIPM (real-time iteration).
- ``BufferedCall``: a CasADi Function evaluated through its zero-copy buffer, which is how
  the planner calls its solvers in a timed step.

The cache directory is ``$MMWAVE_COSIM_CACHE`` if set, else ``~/.cache/mmwave-cosim/jit``
(outside the repository).
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

CACHE_ENV = "MMWAVE_COSIM_CACHE"
# Compiler flags: -O1 compiles the large flat SX code several times faster than -O2/-O3
# and runs about as fast (the code is straight-line arithmetic).
CFLAGS = ("-O1", "-fPIC", "-shared")


def cache_dir() -> Path:
    root = os.environ.get(CACHE_ENV)
    path = Path(root) if root else Path.home() / ".cache" / "mmwave-cosim" / "jit"
    path.mkdir(parents=True, exist_ok=True)
    return path


# How many libraries this process compiled (the tests check that a cache hit compiles none).
compile_count = 0


def compiled_library(prefix: str, functions: list[ca.Function]) -> str:
    """Path of a shared library exporting ``functions`` (compiled now unless cached)."""
    cg = ca.CodeGenerator(f"{prefix}.c", {"with_header": False, "verbose": False})
    for f in functions:
        cg.add(f)
    return compiled_library_from_source(prefix, cg.dump())


def compiled_library_from_source(prefix: str, source: str) -> str:
    """Path of the shared library of C ``source`` (compiled now unless cached)."""
    global compile_count
    digest = hashlib.sha256((" ".join(CFLAGS) + "\n" + source).encode()).hexdigest()[:20]
    directory = cache_dir()
    lib = directory / f"{prefix}_{digest}.so"
    if lib.exists():
        return str(lib)
    print(f"[planner] compiling {prefix} ({len(source) // 1024} kB of C) into {lib} "
          "(once per problem; cached)", file=sys.stderr, flush=True)
    with tempfile.TemporaryDirectory(dir=directory) as tmp:
        c_file = Path(tmp) / f"{prefix}.c"
        c_file.write_text(source)
        tmp_lib = Path(tmp) / lib.name
        subprocess.run(["gcc", *CFLAGS, str(c_file), "-o", str(tmp_lib), "-lm"], check=True)
        os.replace(tmp_lib, lib)          # atomic: a concurrent build never sees half a file
    compile_count += 1
    return str(lib)


class BufferedCall:
    """A CasADi Function called through ``Function.buffer()``: numpy arrays in and out, no
    conversion.

    Why not ``f(x0=..., ...)``: CasADi's Python binding converts every numpy argument
    element by element into a DM and builds a DM for every output, a fixed cost on every
    call of a timed step; the buffer passes pointers (measured: benchmarks/NOTES.md
    "Planner solver settings").

    ``call(**inputs)`` takes every input by name (missing ones keep their last value) and
    returns the outputs by name, as fresh arrays (the buffer's own are reused next call).
    ``stats()`` is the statistics of the buffer's evaluation (a solver's return status,
    iterations).
    """

    def __init__(self, f: ca.Function):
        self.function = f
        for i in range(f.n_in()):
            assert f.sparsity_in(i).is_dense(), f"{f.name()}: input {f.name_in(i)} is sparse"
        for i in range(f.n_out()):
            assert f.sparsity_out(i).is_dense(), f"{f.name()}: output {f.name_out(i)} is sparse"
        self._buffer, self._evaluate = f.buffer()
        self._inputs = {f.name_in(i): np.zeros(f.nnz_in(i)) for i in range(f.n_in())}
        self._outputs = {f.name_out(i): np.zeros(f.nnz_out(i)) for i in range(f.n_out())}
        # The buffer keeps raw pointers: these arrays live as long as self.
        for i, array in enumerate(self._inputs.values()):
            self._buffer.set_arg(i, memoryview(array))
        for i, array in enumerate(self._outputs.values()):
            self._buffer.set_res(i, memoryview(array))

    def call(self, **inputs) -> dict[str, np.ndarray]:
        for name, value in inputs.items():
            self._inputs[name][:] = value
        self._evaluate()
        return {name: array.copy() for name, array in self._outputs.items()}

    def reset(self) -> None:
        """Every input back to zero, as after construction (a reused solver must not
        start from its last caller's inputs)."""
        for array in self._inputs.values():
            array[:] = 0.0

    def stats(self) -> dict:
        return self._buffer.stats()


class RtiStep:
    """One Gauss-Newton SQP step: min_dw 1/2 dw' H dw + grad' dw s.t. linearised rows.

    ``qp_data(w, p) -> (H, grad, g, J)`` is given by the planner (H the Gauss-Newton
    Hessian, PSD and stage-wise block diagonal; J the constraint Jacobian in the
    [x0 u0 x1 u1 ... xN] / [gap_k, con_k] layout that HPIPM's structure detection reads).

    The QP's data, its bounds around w and the HPIPM solve are one CasADi function
    (``step``), called once per step: one call from Python instead of two, with identical
    iterates (measured: benchmarks/NOTES.md "Real-time iteration (sqp_rti)"). CasADi's
    HPIPM interface ignores a dual start (and the primal start with HPIPM's warm_start
    off), so the step takes none.
    """

    def calls(self) -> tuple[BufferedCall, ...]:
        return (self.step,)

    def variant(self, **hpipm_options) -> "RtiStep":
        """The same QP with other HPIPM options (e.g. iter_max=1 to force failures)."""
        return RtiStep(self._qp_data, {**self._hpipm_opts, **hpipm_options}, self._inf)

    def __init__(self, qp_data: ca.Function, hpipm_opts: dict, inf: float):
        self._qp_data, self._hpipm_opts, self._inf = qp_data, dict(hpipm_opts), inf
        h_sp = qp_data.sparsity_out(0)
        a_sp = qp_data.sparsity_out(3)
        opts = {"hpipm": hpipm_opts, "inf": inf, "error_on_fail": False, "print_problem": False,
                "print_time": False, "verbose": False}
        conic = ca.conic("nmpc_rti_qp", "hpipm", {"h": h_sp, "a": a_sp}, opts)
        n, n_g = h_sp.size1(), a_sp.size1()
        w = ca.MX.sym("w", n)
        p = ca.MX.sym("p", qp_data.sparsity_in(1).size1())
        lbx, ubx = ca.MX.sym("lbx", n), ca.MX.sym("ubx", n)
        lbg, ubg = ca.MX.sym("lbg", n_g), ca.MX.sym("ubg", n_g)
        H, grad, g, J = qp_data(w, p)
        # Bounds on the step dw, clipped to +-inf (the finite number HPIPM gets for an
        # infinite bound).
        qp = conic(h=H, g=grad, a=J, lbx=ca.fmax(lbx - w, -inf), ubx=ca.fmin(ubx - w, inf),
                     lba=ca.fmax(lbg - g, -inf), uba=ca.fmin(ubg - g, inf))
        self.step = BufferedCall(ca.Function(
            "nmpc_rti_step", [w, p, lbx, ubx, lbg, ubg], [w + qp["x"], qp["lam_x"], qp["lam_a"]],
            ["w", "p", "lbx", "ubx", "lbg", "ubg"], ["w_next", "lam_x", "lam_g"]))

    def solve(self, w, p, lbx, ubx, lbg, ubg, lam_g=None):
        """The step from w (``lam_g`` unused: the Gauss-Newton Hessian has no constraint
        curvature): returns (w + dw, lam_x, lam_g, success, status, qp_iterations)."""
        out = self.step.call(w=w, p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        w_new, lam_x, lam_g = out["w_next"], out["lam_x"], out["lam_g"]
        # The function's statistics are its QP solver's (the only solver inside).
        stats = self.step.stats()
        success = bool(stats.get("success", False)) and bool(np.all(np.isfinite(w_new)))
        status = str(stats.get("return_status", "unknown"))
        iterations = int(stats.get("iter_count", -1))
        return w_new, lam_x, lam_g, success, status, iterations


class ConvexifiedSqpStep:
    """One exact-Hessian SQP step with a merit line search, for costs that are not sums of
    squares (energy_nmpc):

        min_dw 1/2 dw' H+ dw + grad f' dw   s.t. the rows linearised at w, bounds on w + dw
        H+ = the Lagrangian's Hessian with each stage block's eigenvalues lambda replaced
             by max(|lambda|, margin)
        w+ = w + alpha dw,  alpha the first of 1, 1/2, 1/4, 1/8 with phi(w + alpha dw) <= phi(w),
        phi(w) = f(w) + nu sum(row violations)

    A Gauss-Newton Hessian leaves out the curvature that decides energy_nmpc's speed (its
    cost is motion power, a product of speed and acceleration, and a cost-to-go, not a sum
    of squares: docs/model.md, "energy_nmpc"). The Lagrangian's Hessian is block diagonal by
    stage in the OCP layout (every term of stage j depends on [x_j, c_j] only), so making it
    positive definite is a batched eigendecomposition of small blocks (numpy) between two
    CasADi calls: the blocks at (w, p, lam_g), then the QP with them (HPIPM). Reflecting
    the negative eigenvalues (rather than clipping them at the margin) keeps a large step
    out of the directions of negative curvature, which otherwise made the speed chatter at
    the goal. CasADi's sqpmethod offers the same (convexify_strategy 'eigen-reflect', a
    line search); the step is written here to share RtiStep's buffered calls, HPIPM options,
    retry and Ipopt fallback, and to refuse a step that lowers no merit (benchmarks/NOTES.md,
    "energy_nmpc's real-time iteration").

    When no step length decreases phi, the step is not taken: ``solve`` reports
    'no_descent' and the planner solves that decision with Ipopt instead.
    """

    #: Step lengths tried, longest first.
    STEP_LENGTHS = (1.0, 0.5, 0.25, 0.125)

    def __init__(self, lagrangian_blocks: ca.Function, qp_data: ca.Function,
                 merit: ca.Function, blocks: list[tuple[int, int]], hpipm_opts: dict,
                 inf: float, margin: float):
        self._args = (lagrangian_blocks, qp_data, merit, blocks, dict(hpipm_opts), inf, margin)
        self._margin = margin
        self._hessian = BufferedCall(lagrangian_blocks)
        self._merit = BufferedCall(merit)
        self._sizes = [b - a for a, b in blocks]
        assert len(set(self._sizes[:-1])) == 1, "stage blocks of equal size"
        n, n_g = qp_data.sparsity_in(0).size1(), qp_data.sparsity_out(1).size1()
        # H+ as a block-diagonal matrix of dense blocks, from its entries.
        h_entries = ca.MX.sym("h", sum(s * s for s in self._sizes))
        parts, offset = [], 0
        for s in self._sizes:
            parts.append(ca.reshape(h_entries[offset:offset + s * s], s, s))
            offset += s * s
        H = ca.diagcat(*parts)
        w = ca.MX.sym("w", n)
        p = ca.MX.sym("p", qp_data.sparsity_in(1).size1())
        lbx, ubx = ca.MX.sym("lbx", n), ca.MX.sym("ubx", n)
        lbg, ubg = ca.MX.sym("lbg", n_g), ca.MX.sym("ubg", n_g)
        grad, g, J = qp_data(w, p)
        opts = {"hpipm": hpipm_opts, "inf": inf, "error_on_fail": False, "print_problem": False,
                "print_time": False, "verbose": False}
        conic = ca.conic("nmpc_sqp_qp", "hpipm", {"h": H.sparsity(), "a": J.sparsity()}, opts)
        qp = conic(h=H, g=grad, a=J, lbx=ca.fmax(lbx - w, -inf), ubx=ca.fmin(ubx - w, inf),
                   lba=ca.fmax(lbg - g, -inf), uba=ca.fmin(ubg - g, inf))
        self.step = BufferedCall(ca.Function(
            "nmpc_sqp_step", [w, p, h_entries, lbx, ubx, lbg, ubg],
            [qp["x"], qp["lam_x"], qp["lam_a"]],
            ["w", "p", "h", "lbx", "ubx", "lbg", "ubg"], ["dw", "lam_x", "lam_g"]))

    def variant(self, **hpipm_options) -> "ConvexifiedSqpStep":
        """The same step with other HPIPM options."""
        hess, qp_data, merit, blocks, opts, inf, margin = self._args
        return ConvexifiedSqpStep(hess, qp_data, merit, blocks, {**opts, **hpipm_options},
                                  inf, margin)

    def calls(self) -> tuple[BufferedCall, ...]:
        return self._hessian, self._merit, self.step

    def convexified_hessian(self, w, p, lam_g) -> np.ndarray:
        """The entries of H+, block after block (each block symmetric, so its storage
        order does not matter)."""
        h = self._hessian.call(w=w, p=p, lam_g=lam_g)["h"]
        s, n_stages = self._sizes[0], len(self._sizes) - 1
        out = []
        for part, size in ((h[:n_stages * s * s], s), (h[n_stages * s * s:], self._sizes[-1])):
            blocks = part.reshape(-1, size, size)
            values, vectors = np.linalg.eigh(0.5 * (blocks + np.transpose(blocks, (0, 2, 1))))
            values = np.maximum(np.abs(values), self._margin)
            out.append(np.einsum("bij,bj,bkj->bik", vectors, values, vectors).reshape(-1))
        return np.concatenate(out)

    def solve(self, w, p, lbx, ubx, lbg, ubg, lam_g):
        """The step from (w, lam_g): returns (w+, lam_x, lam_g+, success, status,
        qp_iterations); status 'no_descent' when no step length decreases the merit."""
        h = self.convexified_hessian(w, p, lam_g)
        out = self.step.call(w=w, p=p, h=h, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        dw, lam_x, lam_g_qp = out["dw"], out["lam_x"], out["lam_g"]
        stats = self.step.stats()
        iterations = int(stats.get("iter_count", -1))
        if not (bool(stats.get("success", False)) and bool(np.all(np.isfinite(dw)))):
            return w, lam_x, lam_g, False, str(stats.get("return_status", "unknown")), iterations

        def merit(x):
            return float(self._merit.call(w=x, p=p, lbg=lbg, ubg=ubg)["phi"][0])

        phi = merit(w)
        for alpha in self.STEP_LENGTHS:
            if merit(w + alpha * dw) <= phi:
                return (w + alpha * dw, lam_x, lam_g + alpha * (lam_g_qp - lam_g), True,
                        "step" if alpha == 1.0 else f"step {alpha:g}", iterations)
        return w, lam_x, lam_g, False, "no_descent", iterations
