"""The true dynamics as a CasADi expression, and a compiled, batched RK2/RK4 step.

Why.  Checking a learned model against the truth over many states and steps (and
differentiating the truth) needs the exact step to be cheap in bulk.  A Python loop over
``pin.aba`` costs tens of microseconds per state; the same step generated to C by CasADi
and mapped over a batch costs well under one.

One source of truth.  The expression is built from the very Pinocchio model the simulator
uses: its kinematic tree (``model.parents``), joint placements (``model.jointPlacements``),
joint motion subspaces (read from Pinocchio's joint data, so the axis and the
revolute/prismatic kind come from Pinocchio), spatial inertias (``model.inertias``) and
gravity (``model.gravity``).  The PyPI ``pin`` wheel has no ``pinocchio.casadi`` (and where
a conda build has it, one implementation tested against ``pin.aba`` is simpler than two), so
:func:`aba` is a generic articulated-body algorithm (Featherstone; the same three passes
and spatial-algebra conventions as Pinocchio's ``aba``: motion vectors linear-first,
``liMi = jointPlacement * jointTransform(q)``) written in CasADi ``SX`` for chains and trees
of 1-DoF revolute, continuous and prismatic joints.  Continuous joints use physmbrl's
minimal angle coordinate.

Steps.  :func:`step_expression` integrates f(s, a) = (v, qdd) with ``tau = B a`` (the
system's actuation matrix; actions are not clipped inside the CasADi functions) plus the
joints' friction torque of :mod:`physmbrl.physics.friction` by classic
RK4 or Ralston RK2 (alpha = 2/3) of :mod:`physmbrl.physics.integrators`, exactly as
:class:`physmbrl.physics.sim.Simulator` does; the result is unwrapped.  :func:`compile_step` wraps
the step and its Jacobians (by CasADi's AD) as ``casadi.Function``s, generates C, compiles
it with the system C compiler into a shared library cached on disk, loads it with
``casadi.external`` and maps it over batches (:class:`CompiledStep`).

Cache.  ``$PHYSMBRL_CACHE`` (default ``~/.cache/physmbrl/casadi``) holds one library per key;
the key hashes every number of the model that enters the dynamics, the actuation matrix,
dt, the integrator, the compiler flags and the physmbrl and CasADi versions, so a changed
model never loads a stale library.  Without a C compiler the step falls back to CasADi's
virtual machine with a :class:`CompilerWarning` (or raises
:class:`~physmbrl.errors.CompilerNotFoundError` when ``compile=True``).

One module, although over 400 lines: the expression, its code generation, the cache and the
batched evaluation are one pipeline behind one entry point (:func:`compile_step`), and they
are coupled through the cache: the key hashes the same joint table :func:`aba` is built
from, and ``CODEGEN_REVISION`` must be bumped whenever the generated expression changes,
which is hard to forget with the expression in the same file.
"""

from __future__ import annotations

import hashlib
import os
import shlex
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import casadi as ca
import numpy as np
import pinocchio as pin

from .. import __version__
from ..errors import CompilationError, CompilerNotFoundError, ShapeError, UnsupportedJointError
from .friction import DEFAULT_COULOMB_SMOOTHING, check_smoothing
from .integrators import STEPS, check_integrator
from .system import SUPPORTED_JOINTS, System

DEFAULT_CFLAGS = "-O2 -fPIC -shared"
PARALLELIZATIONS = ("serial", "thread")
# Bump when the generated code changes for the same model, so cached libraries are rebuilt.
CODEGEN_REVISION = 3


class CompilerWarning(UserWarning):
    """The compiled step is unavailable and CasADi's (slower) virtual machine is used."""


# -- spatial algebra in SX (Pinocchio's conventions: motion = (linear, angular)) -------------
def _skew(x):
    return ca.vertcat(ca.horzcat(0, -x[2], x[1]),
                      ca.horzcat(x[2], 0, -x[0]),
                      ca.horzcat(-x[1], x[0], 0))


def _act_inv_motion(R, p, m):
    """Motion m expressed in the parent frame -> in the child frame (SE3.actInv)."""
    lin, ang = m[:3], m[3:]
    return ca.vertcat(ca.mtimes(R.T, lin - ca.cross(p, ang)), ca.mtimes(R.T, ang))


def _act_force(R, p, f):
    """Force f in the child frame -> in the parent frame (SE3.act on a force)."""
    lin = ca.mtimes(R, f[:3])
    return ca.vertcat(lin, ca.cross(p, lin) + ca.mtimes(R, f[3:]))


def _act_inertia(R, p, Y):
    """Spatial inertia (6x6) in the child frame -> the parent frame: X* Y X^-1."""
    Z = ca.SX.zeros(3, 3)
    px = _skew(p)
    Xs = ca.vertcat(ca.horzcat(R, Z), ca.horzcat(ca.mtimes(px, R), R))  # force transform
    return ca.mtimes([Xs, Y, Xs.T])  # X^-1 = X*^T for a rigid motion


def _cross_motion(v, m):
    vl, w = v[:3], v[3:]
    return ca.vertcat(ca.cross(w, m[:3]) + ca.cross(vl, m[3:]), ca.cross(w, m[3:]))


def _cross_force(v, f):
    vl, w = v[:3], v[3:]
    return ca.vertcat(ca.cross(w, f[:3]), ca.cross(w, f[3:]) + ca.cross(vl, f[:3]))


# -- the model's numbers ---------------------------------------------------------------
def _joint_table(system: System) -> list[dict]:
    """Per joint: parent (our index), kind, motion subspace S (6,), placement R, p, inertia (6x6).

    The motion subspace is read from Pinocchio's joint data at the neutral configuration
    (constant for 1-DoF joints), so the axis convention is Pinocchio's own.
    """
    model = system.model
    data = model.createData()
    pin.forwardKinematics(model, data, pin.neutral(model))
    rows = []
    ours = {0: -1}
    for jid in range(1, model.njoints):
        jm = model.joints[jid]
        name = model.names[jid]
        short = jm.shortname()
        if jm.nv != 1:
            raise UnsupportedJointError(
                f"{system.path}: joint '{name}' is a {short} ({jm.nv} DoF); the CasADi dynamics "
                f"support {SUPPORTED_JOINTS}")
        S = np.asarray(data.joints[jid].S, dtype=float).reshape(6)
        lin, ang = S[:3], S[3:]
        if np.allclose(lin, 0) and np.isclose(np.linalg.norm(ang), 1):
            kind, axis = "revolute", ang
        elif np.allclose(ang, 0) and np.isclose(np.linalg.norm(lin), 1):
            kind, axis = "prismatic", lin
        else:
            raise UnsupportedJointError(
                f"{system.path}: joint '{name}' ({short}) is neither a pure rotation nor a pure "
                f"translation about a fixed axis; the CasADi dynamics support {SUPPORTED_JOINTS}")
        Mp = model.jointPlacements[jid]
        ours[jid] = len(rows)
        rows.append({"name": name, "parent": ours[model.parents[jid]], "kind": kind, "S": S,
                     "axis": axis, "R": np.array(Mp.rotation), "p": np.array(Mp.translation),
                     "Y": np.array(model.inertias[jid].matrix()), "idx_v": jm.idx_v})
    idx = [r["idx_v"] for r in rows]
    if idx != list(range(len(rows))):
        raise UnsupportedJointError(f"{system.path}: unexpected velocity ordering {idx}")
    return rows


def model_fingerprint(system: System) -> str:
    """SHA-256 over every number of the model that enters the dynamics and the actuation."""
    h = hashlib.sha256()
    for r in _joint_table(system):
        h.update(f"{r['parent']}|{r['kind']}|".encode())
        for k in ("S", "R", "p", "Y"):
            h.update(np.ascontiguousarray(r[k], dtype=np.float64).tobytes())
    h.update(np.asarray(system.model.gravity.linear, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(system.actuation_matrix, dtype=np.float64).tobytes())
    if system.has_friction:  # frictionless models keep the key (and the cached libraries) they had
        h.update(b"friction")
        h.update(np.ascontiguousarray(system.friction.damping, dtype=np.float64).tobytes())
        h.update(np.ascontiguousarray(system.friction.coulomb, dtype=np.float64).tobytes())
    return h.hexdigest()


# -- dynamics ---------------------------------------------------------------------------
def aba(system: System, q, v, tau):
    """Forward dynamics qdd = M(q)^-1 (tau - C(q, v) v - G(q)) as a CasADi expression.

    ``q``, ``v``, ``tau`` are (n, 1) CasADi ``SX`` symbols or expressions; q is in minimal
    coordinates (a continuous joint's angle, not its (cos, sin)).
    The articulated-body algorithm: O(n), only scalar divisions (no matrix inverse).
    """
    rows = _joint_table(system)
    n = len(rows)
    g = np.asarray(system.model.gravity.linear, dtype=float)
    Rs, ps, vel, c, IA, pA, U, Dinv, u = ([None] * n for _ in range(9))
    # pass 1: kinematics, velocity products and bias forces, root to tip
    for i, r in enumerate(rows):
        qi = q[i]
        Rp, pp, ax = ca.DM(r["R"]), ca.DM(r["p"]), r["axis"]
        if r["kind"] == "revolute":
            K = _skew(ca.DM(ax))
            Rj = ca.DM.eye(3) + ca.sin(qi) * K + (1 - ca.cos(qi)) * ca.mtimes(K, K)
            Rs[i], ps[i] = ca.mtimes(Rp, Rj), pp
        else:
            Rs[i], ps[i] = Rp, pp + ca.mtimes(Rp, ca.DM(ax)) * qi
        S = ca.DM(r["S"])
        vJ = S * v[i]
        if r["parent"] >= 0:
            vel[i] = _act_inv_motion(Rs[i], ps[i], vel[r["parent"]]) + vJ
        else:
            vel[i] = vJ
        c[i] = _cross_motion(vel[i], vJ)
        Y = ca.DM(r["Y"])
        IA[i] = ca.SX(Y)
        pA[i] = _cross_force(vel[i], ca.mtimes(Y, vel[i]))
    # pass 2: articulated inertias and bias forces, tip to root
    for i in reversed(range(n)):
        S = ca.DM(rows[i]["S"])
        U[i] = ca.mtimes(IA[i], S)
        Dinv[i] = 1.0 / ca.mtimes(S.T, U[i])
        u[i] = tau[i] - ca.mtimes(S.T, pA[i])
        par = rows[i]["parent"]
        if par >= 0:
            Ia = IA[i] - ca.mtimes(U[i], U[i].T) * Dinv[i]
            pa = pA[i] + ca.mtimes(Ia, c[i]) + U[i] * (Dinv[i] * u[i])
            IA[par] = IA[par] + _act_inertia(Rs[i], ps[i], Ia)
            pA[par] = pA[par] + _act_force(Rs[i], ps[i], pa)
    # pass 3: accelerations, root to tip (the base accelerates at -g: gravity as inertia)
    acc = [None] * n
    qdd = [None] * n
    a0 = ca.DM(np.concatenate([-g, np.zeros(3)]))
    for i, r in enumerate(rows):
        par = r["parent"]
        ap = acc[par] if par >= 0 else a0
        ai = _act_inv_motion(Rs[i], ps[i], ap) + c[i]
        qdd[i] = Dinv[i] * (u[i] - ca.mtimes(U[i].T, ai))
        acc[i] = ai + ca.DM(r["S"]) * qdd[i]
    return ca.vertcat(*qdd)


def dynamics_expression(system: System, s, a, coulomb_smoothing: float = DEFAULT_COULOMB_SMOOTHING):
    """f(s, a) = (v, qdd) with tau = B a + tau_friction(v) (B the actuation matrix; no clipping;
    joint friction of :mod:`physmbrl.physics.friction`, Coulomb smoothed by ``coulomb_smoothing``)."""
    n = system.n
    tau = ca.mtimes(ca.DM(system.actuation_matrix), a) if system.n_actuators else ca.DM.zeros(n)
    q, v = s[:n], s[n:]
    if system.has_friction:
        tau = tau + system.friction.torque(v, check_smoothing(coulomb_smoothing))
    return ca.vertcat(v, aba(system, q, v, tau))


def dynamics_function(system: System, coulomb_smoothing: float = DEFAULT_COULOMB_SMOOTHING) -> ca.Function:
    """``casadi.Function('dynamics', [s (2n), a (m)], [f (2n)])`` in SX."""
    s = ca.SX.sym("s", 2 * system.n)
    a = ca.SX.sym("a", system.n_actuators)
    return ca.Function("dynamics", [s, a], [dynamics_expression(system, s, a, coulomb_smoothing)],
                       ["s", "a"], ["f"])


def step_expression(system: System, s, a, integrator: str = "rk2", dt: float | None = None,
                    coulomb_smoothing: float = DEFAULT_COULOMB_SMOOTHING):
    """One RK4 or Ralston-RK2 step of f from s under a constant action a (unwrapped result).

    The simulator's own step (:mod:`physmbrl.physics.integrators`) on ``q = s[:n]``, ``v = s[n:]``
    and the accelerations of :func:`dynamics_function`: the same operations, element by
    element, as the first-order form ``s + h sum_i b_i f(s_i, a)``.
    """
    step = STEPS[check_integrator(integrator)]
    h = float(dt if dt is not None else system.dt)
    n = system.n
    f = dynamics_function(system, coulomb_smoothing)  # one SX graph per stage call, inlined below

    def acc(q, v, a):
        return f(ca.vertcat(q, v), a)[n:]

    q_next, v_next = step(acc, s[:n], s[n:], a, h)
    return ca.vertcat(q_next, v_next)


def step_functions(system: System, integrator: str = "rk2", dt: float | None = None,
                   name: str = "physmbrl_step", coulomb_smoothing: float = DEFAULT_COULOMB_SMOOTHING
                   ) -> tuple[ca.Function, ca.Function]:
    """(step, step_jac) as SX ``casadi.Function``s.

    ``step(s, a) -> s_next``; ``step_jac(s, a) -> (s_next, ds_next_ds, ds_next_da)`` with the
    Jacobians by CasADi's algorithmic differentiation.
    """
    s = ca.SX.sym("s", 2 * system.n)
    a = ca.SX.sym("a", system.n_actuators)
    sn = step_expression(system, s, a, integrator, dt, coulomb_smoothing)
    opts = {"cse": True}  # common-subexpression elimination: fewer operations in the generated C
    step = ca.Function(name, [s, a], [sn], ["s", "a"], ["s_next"], opts)
    # densify: structural zeros (e.g. d/dx of a cart system) would otherwise be left out
    # of the outputs, and the buffered batch evaluation expects dense column-major blocks.
    jac = ca.Function(name + "_jac", [s, a], [sn, ca.densify(ca.jacobian(sn, s)),
                                              ca.densify(ca.jacobian(sn, a))],
                      ["s", "a"], ["s_next", "ds_next_ds", "ds_next_da"], opts)
    return step, jac


# -- compilation and cache ---------------------------------------------------------------
def cache_dir() -> Path:
    """``$PHYSMBRL_CACHE`` if set, else ``~/.cache/physmbrl/casadi``."""
    env = os.environ.get("PHYSMBRL_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "physmbrl" / "casadi"


def find_compiler() -> str | None:
    """The C compiler to use: ``$CC`` if set (and found), else gcc, cc or clang on PATH."""
    cands = [os.environ["CC"]] if os.environ.get("CC") else []
    cands += ["gcc", "cc", "clang"]
    for c in cands:
        path = shutil.which(shlex.split(c)[0]) if c.strip() else None
        if path:
            return path
    return None


def step_cache_key(system: System, integrator: str, dt: float, cflags: str,
                   coulomb_smoothing: float = DEFAULT_COULOMB_SMOOTHING) -> str:
    h = hashlib.sha256()
    h.update(model_fingerprint(system).encode())
    h.update(np.float64(dt).tobytes())
    if system.friction.has_coulomb:
        h.update(b"coulomb_smoothing" + np.float64(coulomb_smoothing).tobytes())
    h.update(f"|{integrator}|{cflags}|physmbrl {__version__}|rev {CODEGEN_REVISION}"
             f"|casadi {ca.__version__}".encode())
    return h.hexdigest()[:20]


def _compile(functions: list[ca.Function], lib: Path, compiler: str, cflags: str) -> None:
    """Generate C for ``functions`` and compile it to ``lib`` (atomically: temp file, rename)."""
    lib.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=lib.parent, prefix=".build-") as tmp:
        cname = lib.stem + ".c"
        cg = ca.CodeGenerator(cname, {"with_header": False})
        for f in functions:
            cg.add(f)
        cg.generate(tmp + os.sep)
        out = Path(tmp) / lib.name
        cmd = [compiler, *shlex.split(cflags), str(Path(tmp) / cname), "-o", str(out), "-lm"]
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            raise CompilationError(f"compiling the CasADi step failed ({' '.join(cmd)}): "
                                   f"{res.stderr.strip()[-2000:]}")
        os.replace(out, lib)


class CompiledStep:
    """The true step of a System over batches: ``step(S, A)`` and ``jacobians(S, A)``.

    Build with :func:`compile_step`.  Inputs are numpy arrays (or anything
    ``np.asarray`` accepts) of one state (2n,) / action (m,) or batches (B, 2n) / (B, m).
    The actions are used as given (not clipped).  Attributes: ``step_function``,
    ``jac_function`` (the per-sample CasADi Functions, external when compiled; map them or
    call them inside other CasADi graphs), ``compiled`` (bool), ``library`` (path or None).

    A batch is evaluated by ``Function.map``: when compiled, the library also holds the
    step mapped over ``CHUNK`` samples *in C* (CasADi's own code generation of the map), so
    the per-call dispatch cost of an external function is paid once per chunk rather than
    once per sample; the batch is one mapped call over its whole chunks plus one over the
    remainder.  Evaluation goes through CasADi's buffer API, straight from and into numpy
    memory.  An instance is not thread-safe (the buffers are shared).
    """

    CHUNK = 64

    def __init__(self, system: System, step_fn: ca.Function, jac_fn: ca.Function, *, integrator: str,
                 dt: float, compiled: bool, library: Path | None, parallelization: str = "serial",
                 threads: int = 1, chunk_fns: tuple[ca.Function, ca.Function] | None = None):
        if parallelization not in PARALLELIZATIONS:
            raise ValueError(f"parallelization must be one of {PARALLELIZATIONS}, got {parallelization!r}")
        self.system = system
        self.step_function = step_fn
        self.jac_function = jac_fn
        self.integrator = integrator
        self.dt = dt
        self.compiled = compiled
        self.library = library
        self.parallelization = parallelization
        self.threads = max(1, int(threads))
        self._fns = {("step", 1): step_fn, ("jac", 1): jac_fn}
        if chunk_fns is not None:
            self._fns[("step", self.CHUNK)], self._fns[("jac", self.CHUNK)] = chunk_fns
        self._maps: dict[tuple[str, int, int], tuple] = {}

    def __repr__(self):
        how = f"compiled {self.library}" if self.compiled else "CasADi VM"
        return f"CompiledStep({self.system.name}, {self.integrator}, dt={self.dt}, {how})"

    def _mapped(self, which: str, width: int, count: int):
        """(function, buffer, eval) of the ``width``-sample function mapped ``count`` times.

        CasADi's low-overhead buffer API evaluates straight from and into numpy memory: a
        (B, d) C-ordered array *is* the column-major (d, B) matrix the mapped function
        takes, so nothing is copied (converting to ``casadi.DM`` and back would cost more
        than the evaluation itself).
        """
        key = (which, width, count)
        if key not in self._maps:
            if len(self._maps) > 32:
                self._maps.clear()
            f = self._fns[(which, width)]
            if count == 1:
                fm = f
            elif self.parallelization == "thread" and self.threads > 1:
                fm = f.map(count, "thread", self.threads)
            else:
                fm = f.map(count, "serial")
            self._maps[key] = (fm, *fm.buffer())
        return self._maps[key]

    def _inputs(self, s, a):
        n, m = self.system.n, self.system.n_actuators
        s = np.asarray(s, dtype=float)
        a = np.asarray(a, dtype=float)
        single = s.ndim == 1
        S = s[None] if single else s
        A = a.reshape(1, -1) if single else a
        if S.ndim != 2 or S.shape[1] != 2 * n or A.shape != (S.shape[0], m):
            raise ShapeError(f"{self.system.name}: expected s (B, {2 * n}) and a (B, {m}) "
                             f"(or unbatched (2n,), (m,)), got {s.shape} and {a.shape}")
        return np.ascontiguousarray(S), np.ascontiguousarray(A), single

    def _eval(self, which: str, S: np.ndarray, A: np.ndarray, outs: list[np.ndarray]) -> None:
        nb = len(S)
        width = self.CHUNK if (which, self.CHUNK) in self._fns and nb >= self.CHUNK else 1
        whole = nb // width * width
        for lo, hi, w in ((0, whole, width), (whole, nb, 1)):
            if hi == lo:
                continue
            _, buf, ev = self._mapped(which, w, (hi - lo) // w)
            buf.set_arg(0, memoryview(S[lo:hi]))
            if A.size:
                buf.set_arg(1, memoryview(A[lo:hi]))
            for i, o in enumerate(outs):
                buf.set_res(i, memoryview(o[lo:hi]))
            ev()

    def step(self, s, a) -> np.ndarray:
        """The unwrapped next state(s), (2n,) or (B, 2n)."""
        S, A, single = self._inputs(s, a)
        out = np.empty_like(S)
        self._eval("step", S, A, [out])
        return out[0] if single else out

    __call__ = step

    def jacobians(self, s, a) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s_next, ds_next_ds, ds_next_da) with shapes (B, 2n), (B, 2n, 2n), (B, 2n, m)."""
        S, A, single = self._inputs(s, a)
        nb, d = S.shape
        m = A.shape[1]
        sn = np.empty_like(S)
        js = np.empty((nb, d, d))  # column-major per sample: js[k] is the transpose
        ja = np.empty((nb, m, d))
        self._eval("jac", S, A, [sn, js, ja])
        js, ja = js.transpose(0, 2, 1), ja.transpose(0, 2, 1)
        if single:
            return sn[0], js[0], ja[0]
        return sn, js, ja


def compile_step(system: System, integrator: str = "rk2", dt: float | None = None, *,
                 compile: bool | str = "auto", cache: str | Path | None = None,
                 cflags: str = DEFAULT_CFLAGS, parallelization: str = "serial",
                 threads: int = 1, coulomb_smoothing: float = DEFAULT_COULOMB_SMOOTHING) -> CompiledStep:
    """The true RK2 (default) or RK4 step of ``system`` as a batched, compiled function.

    Parameters
    ----------
    integrator : ``"rk2"`` (Ralston, alpha = 2/3, what the paper's LNN uses) or ``"rk4"``.
    dt : default ``system.dt``.
    compile : ``"auto"`` compiles when a C compiler is found and otherwise warns
        (:class:`CompilerWarning`) and uses CasADi's virtual machine; ``True`` requires the
        compiled library (:class:`~physmbrl.errors.CompilerNotFoundError` without a
        compiler); ``False`` always uses the virtual machine.
    cache : directory of compiled libraries; default :func:`cache_dir`.  A library already in
        the cache is loaded without compiling (no compiler needed).
    cflags : compiler flags; part of the cache key.
    parallelization, threads : how ``Function.map`` spreads a batch: ``"serial"`` or
        ``"thread"`` with ``threads`` workers.
    coulomb_smoothing : eps of the joints' smoothed Coulomb friction (:mod:`physmbrl.physics.friction`);
        part of the cache key where the system has Coulomb friction.
    """
    check_integrator(integrator)
    if compile not in ("auto", True, False):
        raise ValueError(f"compile must be 'auto', True or False, got {compile!r}")
    h = float(dt if dt is not None else system.dt)
    kw = dict(integrator=integrator, dt=h, parallelization=parallelization, threads=threads)
    eps = check_smoothing(coulomb_smoothing)
    key = step_cache_key(system, integrator, h, cflags, eps)
    name = f"physmbrl_{integrator}_{key}"
    if compile is False:
        step, jac = step_functions(system, integrator, h, name, eps)
        return CompiledStep(system, step, jac, compiled=False, library=None, **kw)
    lib = Path(cache if cache is not None else cache_dir()).expanduser() / f"{name}.so"
    if not lib.is_file():
        compiler = find_compiler()
        if compiler is None:
            msg = ("no C compiler found (looked for $CC, gcc, cc, clang on PATH) to compile the "
                   f"CasADi {integrator} step of {system.name}")
            if compile is True:
                raise CompilerNotFoundError(msg + "; install gcc or set CC, or pass compile=False "
                                                  "to use CasADi's (slower) virtual machine")
            warnings.warn(msg + "; falling back to CasADi's virtual machine (several times slower). "
                                "Install gcc or set CC to compile it.", CompilerWarning, stacklevel=2)
            step, jac = step_functions(system, integrator, h, name, eps)
            return CompiledStep(system, step, jac, compiled=False, library=None, **kw)
        step, jac = step_functions(system, integrator, h, name, eps)
        C = CompiledStep.CHUNK
        chunks = [f.map(f"{f.name()}_x{C}", "serial", C, [], []) for f in (step, jac)]
        _compile([step, jac, *chunks], lib, compiler, cflags)
    step = ca.external(name, str(lib))
    jac = ca.external(name + "_jac", str(lib))
    chunks = tuple(ca.external(f"{nm}_x{CompiledStep.CHUNK}", str(lib)) for nm in (name, name + "_jac"))
    return CompiledStep(system, step, jac, compiled=True, library=lib, chunk_fns=chunks, **kw)
