"""A rigid-body system: a URDF loaded into Pinocchio, plus what the tasks need to know.

One :class:`System` flows from the URDF to the simulator, the symbolic step, the learned
models, the analysis and the viewer; nothing downstream re-derives facts by name.

Coordinates.  physmbrl uses *minimal* coordinates: one position ``q[i]`` and one velocity
``v[i]`` per degree of freedom (``n = model.nv``).  For revolute and prismatic joints this
is Pinocchio's configuration itself.  Continuous (unbounded revolute) joints, which
Pinocchio stores as ``(cos q, sin q)``, are supported: :meth:`System.to_pinocchio`
converts.  Floating, planar and other multi-DoF joints (and types URDF does not define, such as
spherical) are refused.  There is no floating base: the URDF's root link is fixed to the world.

Angles.  Revolute coordinates are kept in [-pi, pi) by :func:`wrap_angle`, the one angle
wrap of the package (the simulator after each step, the analysis on its trajectories).

Loading.  :func:`load_system` takes a System, a path to a URDF, or the name of one of the
paper's systems in ``urdf/`` (:data:`physmbrl.paper.SYSTEMS`, see README.md, Systems).

Checked at load (:class:`~physmbrl.errors.PhysicsError`, naming the link, joint or attribute
and the value; the XML checks are :mod:`physmbrl.physics.urdf`'s).  Every link's ``<inertial>`` is read from the XML itself, because urdfdom
(Pinocchio's parser) prints "Could not parse inertial element" and then *zeroes* it: its mass,
origin and inertia must be finite numbers, the mass non-negative, the mass, the inertia's entries,
every ``<origin xyz>`` and every moving joint's effort within the bounds of :mod:`physmbrl.physics.urdf`
(:data:`~physmbrl.physics.urdf.MAX_MASS` ...: values no robot has, refused rather than overflowing
into NaN energies), the inertia tensor positive
semi-definite (zero is a point mass) with principal moments obeying the triangle inequality
(``I1 + I2 >= I3``), both up to :data:`physmbrl.physics.urdf.INERTIA_RTOL`; what Pinocchio loaded is compared with
it.  The mass matrix must be positive definite (:meth:`System._check_mass_matrix`): a moving
link, or subtree, without mass is named at load.  Massless fixed frames and massless
intermediate links whose children carry the inertia are fine.  Gravity and dt must be finite
numbers.  Joint ``<dynamics damping friction>`` must be non-negative numbers: they are
simulated (:mod:`physmbrl.physics.friction`).  Every joint's type, parent, child, ``<origin>``,
``<axis>`` (a non-zero direction) and ``<limit>`` (finite numbers, effort and velocity present
and, on a moving joint, non-negative) are read from the XML too (:class:`~physmbrl.errors.URDFError`
naming the joint), before urdfdom could print C++ errors and refuse the file without naming it.
Position limits and ``<mimic>`` are ignored by the simulator: it warns once at load, naming the
joints.
"""

from __future__ import annotations

import contextlib
import difflib
import math
import warnings
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from ..errors import PhysicsError, ShapeError, UnsupportedJointError, URDFError
from .friction import DEFAULT_COULOMB_SMOOTHING, JointFriction
from .urdf import (SUPPORTED_JOINTS, check_inertials, check_joint_dynamics,
                       check_joints, moving_ancestors, read_urdf_xml)

DEFAULT_DT = 0.01
DEFAULT_GRAVITY = 9.81
URDF_DIR = Path(__file__).resolve().parent.parent / "urdf"  # package data (pyproject.toml); ./urdf links here

# Pinocchio joint models of one degree of freedom that physmbrl simulates.
_REVOLUTE = {"JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned"}
_CONTINUOUS = {"JointModelRUBX", "JointModelRUBY", "JointModelRUBZ",
               "JointModelRevoluteUnboundedUnaligned"}
_PRISMATIC = {"JointModelPX", "JointModelPY", "JointModelPZ", "JointModelPrismaticUnaligned"}
# Mass-matrix check (at q = 0 and two fixed random configurations): a joint whose diagonal
# entry is below MASS_MATRIX_RTOL x the largest moves nothing; with the diagonal scaled to 1,
# a smallest eigenvalue below MASS_MATRIX_RTOL is a singular coupling.  The robots checked
# (urdf/, example-robot-data's double pendulum, UR5, Panda) have it above 0.05.
MASS_MATRIX_RTOL = 1e-9
# Position limits the simulator does not enforce but that restrict nothing either: a revolute
# range of a full turn (angles are wrapped) and a prismatic rail reaching +-UNBOUNDED_RAIL m
# (the paper's carts: +-100 m; their task leaves the rail at 2 m).  Others are warned about.
FULL_TURN_ATOL = 1e-3
UNBOUNDED_RAIL = 100.0


def wrap_angle(theta):
    """Angle(s) mapped to [-pi, pi) by adding a multiple of 2 pi: ``(theta + pi) mod 2 pi - pi``.

    On numpy arrays and floats; on a torch tensor ``%`` is ``torch.remainder``, the same
    (floored) definition.
    """
    return (theta + np.pi) % (2 * np.pi) - np.pi


@dataclass(frozen=True)
class Joint:
    """One degree of freedom of the chain."""

    name: str
    kind: str  # "revolute" or "prismatic"
    continuous: bool  # revolute stored as (cos, sin) by Pinocchio
    idx_q: int  # index into Pinocchio's configuration vector
    idx_v: int  # index into the velocity vector (= index in minimal coordinates)
    parent: int  # index (in System.joints) of the parent joint, -1 at the root
    scale: float  # actuation scale (URDF <limit effort>), 0 for a passive joint

    @property
    def actuated(self) -> bool:
        return self.scale > 0.0


@contextlib.contextmanager
def urdfdom_messages():
    """Collect what urdfdom (C++, console_bridge) writes to file descriptor 2 while the block
    runs, so that its multi-line "Error: ... at line N in .../pose.cpp" text becomes one line of
    physmbrl's error or warning; yields a list whose one item is set to those errors, joined
    by "; " ("" when it printed nothing)."""
    import os
    import sys
    import tempfile

    said = [""]
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no usable fd 2 (an embedding): leave it alone
        yield said
        return
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield said
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            text = tmp.read().decode("utf-8", "replace")
            errors = [x.split(":", 1)[1].strip() for x in text.splitlines()
                      if x.strip().startswith(("Error:", "Warning:"))]
            rest = [x.strip() for x in text.splitlines() if x.strip() and not x.strip().startswith("at line")]
            said[0] = "; ".join(errors or rest)


def bundled_systems() -> list[str]:
    """The names :func:`resolve_urdf` resolves: the URDFs in ``urdf/`` (the paper's systems and
    their damped variants)."""
    return sorted(p.stem for p in URDF_DIR.glob("*.urdf"))


def _not_a_urdf_file(path: Path) -> str:
    """Why ``path`` (not a regular file) cannot be read, naming the bundled systems for a bare name."""
    if path.is_dir():
        return f"{path} is a directory, not a URDF file"
    if path.exists():
        return f"{path} is not a regular file"
    msg = f"URDF file not found: {path}"
    if path.suffix == "" and len(path.parts) == 1:  # a name, as resolve_urdf reads one
        names = bundled_systems()
        close = difflib.get_close_matches(path.name, names, n=1)
        guess = f" (did you mean '{close[0]}'?)" if close else ""
        msg += f", and no bundled system has that name{guess}; bundled systems: {', '.join(names)}"
    return msg


def check_scalar(value, name: str, where: str = "") -> float:
    """``value`` as a finite float, else :class:`PhysicsError` naming ``name`` and the value."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise PhysicsError(f"{where}{name} must be a finite number, got {value!r}") from None
    if arr.shape != ():
        raise PhysicsError(f"{where}{name} must be a single number, got {value!r} (shape {arr.shape})")
    x = float(arr)
    if not math.isfinite(x):
        raise PhysicsError(f"{where}{name} must be a finite number, got {value!r}")
    return x


def check_time_step(dt, where: str = "") -> float:
    """A positive, finite time step, else :class:`PhysicsError`."""
    x = check_scalar(dt, "time step dt", where)
    if x <= 0:
        raise PhysicsError(f"{where}time step dt must be positive, got {dt!r}")
    return x


class System:
    """A URDF as a Pinocchio model with joint kinds, actuation, gravity and time step.

    Parameters
    ----------
    urdf : path to the URDF file.
    gravity : magnitude of gravity along -z (a finite number).  Default: the ``gravity``
        attribute of the URDF's ``<physmbrl>`` element if present, else 9.81.
    dt : control time step (positive, finite).  Default: the ``dt`` attribute of
        ``<physmbrl>``, else 0.01.
    unphysical_inertia : ``"refuse"`` (default) or ``"warn"``: what to do with a link whose
        inertia tensor is not positive semi-definite or breaks the triangle inequality of its
        principal moments (several published robots, e.g. example-robot-data's ANYmal, have
        such links).  Non-numbers, missing elements and negative masses are always refused.

    Raises :class:`~physmbrl.errors.PhysicsError` (a ValueError) for the checks listed in the
    module docstring, and warns (UserWarning, once per load) about what the URDF says but
    the simulator ignores: position limits, ``<mimic>``.  Joint damping and Coulomb friction
    are simulated: ``friction`` (:class:`~physmbrl.physics.friction.JointFriction`) holds them.
    """

    def __init__(self, urdf: str | Path, gravity: float | None = None, dt: float | None = None,
                 unphysical_inertia: str = "refuse"):
        if unphysical_inertia not in ("refuse", "warn"):
            raise ValueError(f"unphysical_inertia must be 'refuse' or 'warn', got {unphysical_inertia!r}")
        self.path = resolve_urdf(urdf)  # a path, or a bundled system's name ("acrobot")
        if not self.path.is_file():
            raise URDFError(_not_a_urdf_file(self.path))
        root = read_urdf_xml(self.path)
        meta = root.find("physmbrl")
        meta = {} if meta is None else meta.attrib
        self.name = root.get("name") or self.path.stem
        self.gravity = self._setting("gravity", gravity, meta, DEFAULT_GRAVITY)
        self.dt = self._setting("dt", dt, meta, DEFAULT_DT)
        link_masses = check_inertials(root, self.path, unphysical_inertia)  # before urdfdom can zero a bad one
        check_joint_dynamics(root, self.path)
        check_joints(root, self.path)
        with urdfdom_messages() as said:  # urdfdom's C++ errors, off the user's terminal
            try:
                self.model = pin.buildModelFromUrdf(str(self.path))
                err = None
            except Exception as e:  # Pinocchio raises ValueError/RuntimeError with C++ text
                err = e
        if err is not None:
            why = f"urdfdom: {said[0]}" if said[0] else str(err)
            raise URDFError(f"Pinocchio could not load {self.path}: {why}")
        self._check_loaded_masses(root, link_masses)
        self.model.gravity.linear = np.array([0.0, 0.0, -self.gravity])
        self.data = self.model.createData()
        self.joints = self._read_joints()
        self.n = len(self.joints)
        if self.n == 0:
            raise URDFError(f"{self.path}: the URDF has no movable joint")
        self.friction = self._read_friction()
        self._warn_ignored_joint_elements(root)
        self._build_index_arrays()
        self._check_mass_matrix()
        if said[0]:  # loaded and checked, but urdfdom left out what it could not parse (e.g. a <visual>)
            warnings.warn(f"{self.path}: urdfdom could not parse part of the URDF and left it out: "
                          f"{said[0]}", stacklevel=2)

    # -- checks at load -------------------------------------------------------------------
    def _setting(self, key: str, given, meta: dict, default: float) -> float:
        """gravity or dt: the argument if given, else ``<physmbrl key=...>``, else the default."""
        if given is not None:
            where, value = f"{self.path}: ", given
        elif key in meta:
            where, value = f'{self.path}: <physmbrl {key}="{meta[key]}">: ', meta[key]
        else:
            return default
        return check_time_step(value, where) if key == "dt" else check_scalar(value, key, where)

    def _check_loaded_masses(self, root: ET.Element, link_masses: dict[str, float]) -> None:
        """What Pinocchio loaded against the XML: urdfdom zeroes an ``<inertial>`` it cannot parse
        (printing "Could not parse inertial element"); the XML check above mirrors its number
        syntax, this catches what slips through (e.g. a tab between vector components)."""
        expected: dict[str, float] = {}
        links: dict[str, list[str]] = {}
        for link, joint in moving_ancestors(root).items():
            expected[joint] = expected.get(joint, 0.0) + link_masses.get(link, 0.0)
            links.setdefault(joint, []).append(link)
        for jid in range(self.model.njoints):
            name = self.model.names[jid]
            want, got = expected.get(name, 0.0), float(self.model.inertias[jid].mass)
            if abs(got - want) > 1e-9 * max(1.0, abs(want)):
                bad = [x for x in links.get(name, []) if link_masses.get(x, 0.0) != 0.0] or links.get(name, [])
                raise PhysicsError(
                    f"{self.path}: urdfdom could not parse the <inertial> of link(s) "
                    f"{', '.join(repr(x) for x in bad)}: Pinocchio loaded {got:g} kg where the URDF "
                    f"says {want:g} kg (write its numbers separated by single spaces)")

    def _read_friction(self) -> JointFriction:
        """Every joint's ``<dynamics damping friction>`` as Pinocchio loaded it (physmbrl's
        joint order; checked in the XML by :func:`~physmbrl.physics.urdf.check_joint_dynamics` before loading)."""
        idx_v = [x.idx_v for x in self.joints]
        return JointFriction(damping=np.array(self.model.damping)[idx_v].astype(float),
                             coulomb=np.array(self.model.friction)[idx_v].astype(float))

    @property
    def has_friction(self) -> bool:
        """True if some joint has damping or Coulomb friction (the URDF's ``<dynamics>``)."""
        return self.friction.any

    def friction_torque(self, v, coulomb_smoothing: float = DEFAULT_COULOMB_SMOOTHING):
        """tau_friction(v) (..., n) of :mod:`physmbrl.physics.friction` (zeros for a frictionless system)."""
        return self.friction.torque(np.asarray(v, float), coulomb_smoothing)

    def _warn_ignored_joint_elements(self, root: ET.Element) -> None:
        """Warn once, naming the joints, about position limits and ``<mimic>``, which the
        simulator ignores (it integrates every joint freely and independently)."""
        limited = []
        for x in self.joints:
            if x.continuous:
                continue
            lo = float(self.model.lowerPositionLimit[x.idx_q])
            hi = float(self.model.upperPositionLimit[x.idx_q])
            if x.kind == "revolute":
                free = hi - lo >= 2 * math.pi - FULL_TURN_ATOL
            else:
                free = lo <= -UNBOUNDED_RAIL and hi >= UNBOUNDED_RAIL
            if not free:
                limited.append(f"{x.name} [{lo:g}, {hi:g}]")
        if limited:
            warnings.warn(f"{self.path}: joint position limits in the URDF are ignored (physmbrl does "
                          f"not enforce them): {', '.join(limited)}", stacklevel=3)
        mimics = [f"{j.get('name')} (mimics {j.find('mimic').get('joint')})"
                  for j in root.findall("joint") if j.find("mimic") is not None]
        if mimics:
            warnings.warn(f"{self.path}: <mimic> in the URDF is ignored, these joints move "
                          f"independently: {', '.join(mimics)}", stacklevel=3)

    def _check_mass_matrix(self) -> None:
        """M(q) positive definite at q = 0 and at two fixed random configurations, else a
        :class:`PhysicsError` naming the joint(s) and the links they move."""
        rng = np.random.default_rng(0)
        data = self.model.createData()
        pin.computeSubtreeMasses(self.model, data)
        for q in (np.zeros(self.n), *rng.uniform(-np.pi, np.pi, (2, self.n))):
            M = self.mass_matrix(q)
            d = np.diag(M).copy()
            at = "" if not q.any() else f" at q = [{', '.join(f'{x:.3g}' for x in q)}]"
            for i in np.flatnonzero(~(d > MASS_MATRIX_RTOL * d.max())):
                jid = int(i) + 1  # one Pinocchio joint per degree of freedom, in order
                mass = float(data.mass[jid])
                links = self._links_moved_by(jid)
                moved = ("link " if len(links) == 1 else "links ") + ", ".join(repr(x) for x in links)
                what = ("no mass" if mass <= 0 else
                        f"{mass:g} kg but no inertia about the joint's axis{at} (the mass lies on the "
                        "axis and the rotational inertia is zero)")
                raise PhysicsError(
                    f"{self.path}: joint '{self.joints[i].name}' moves {moved} with {what}: the mass "
                    "matrix is singular; give the moving links a positive <mass> and <inertia> "
                    "(massless fixed frames are fine)")
            scale = 1.0 / np.sqrt(d)
            lam, vec = np.linalg.eigh(M * np.outer(scale, scale))
            if lam[0] <= MASS_MATRIX_RTOL:
                names = [self.joints[i].name for i in np.flatnonzero(np.abs(vec[:, 0]) >= 0.1)]
                moved = sorted({x for i in np.flatnonzero(np.abs(vec[:, 0]) >= 0.1)
                                for x in self._direct_links(int(i) + 1)})
                raise PhysicsError(
                    f"{self.path}: the mass matrix is singular{at}: joints "
                    f"{', '.join(repr(x) for x in names)} move no independent inertia (check the "
                    f"<mass> and <inertia> of link(s) {', '.join(repr(x) for x in moved)})")

    def _direct_links(self, jid: int) -> list[str]:
        return [f.name for f in self.model.frames if f.type == pin.FrameType.BODY and f.parentJoint == jid]

    def _links_moved_by(self, jid: int) -> list[str]:
        sub = set(self.model.subtrees[jid])
        return [f.name for f in self.model.frames if f.type == pin.FrameType.BODY and f.parentJoint in sub]

    # -- structure ------------------------------------------------------------------
    def _read_joints(self) -> list[Joint]:
        joints: list[Joint] = []
        pin_to_ours: dict[int, int] = {0: -1}
        for jid in range(1, self.model.njoints):
            jm = self.model.joints[jid]
            kind = jm.shortname()
            name = self.model.names[jid]
            if kind in _REVOLUTE:
                jkind, cont = "revolute", False
            elif kind in _CONTINUOUS:
                jkind, cont = "revolute", True
            elif kind in _PRISMATIC:
                jkind, cont = "prismatic", False
            else:
                raise UnsupportedJointError(
                    f"{self.path}: joint '{name}' is a {kind} ({jm.nv} DoF); "
                    f"physmbrl supports {SUPPORTED_JOINTS}")
            parent = pin_to_ours[self.model.parents[jid]]
            scale = float(self.model.effortLimit[jm.idx_v])
            if not math.isfinite(scale) or scale < 0:
                raise URDFError(f"{self.path}: joint '{name}' has effort limit {scale}; "
                                "use a non-negative actuation scale (0 = passive)")
            pin_to_ours[jid] = len(joints)
            joints.append(Joint(name, jkind, cont, jm.idx_q, jm.idx_v, parent, scale))
        return joints

    def _build_index_arrays(self) -> None:
        j = self.joints
        self.revolute = np.array([x.kind == "revolute" for x in j])
        self.prismatic = ~self.revolute
        self.revolute_idx = np.flatnonzero(self.revolute)
        self.prismatic_idx = np.flatnonzero(self.prismatic)
        self.actuated_idx = np.array([i for i, x in enumerate(j) if x.actuated], dtype=int)
        self.n_actuators = len(self.actuated_idx)
        self.scales = np.array([x.scale for x in j])[self.actuated_idx]
        # tau = B @ (scales * a): maps an action in [-1, 1]^n_actuators to joint torques.
        self.actuation_matrix = np.zeros((self.n, self.n_actuators))
        self.actuation_matrix[self.actuated_idx, np.arange(self.n_actuators)] = self.scales
        self.has_continuous = any(x.continuous for x in j)
        self._pin_nq = self.model.nq
        # Absolute angle of each revolute link: sum of the revolute joint angles from the
        # root to it (for planar chains about parallel axes this is the link's angle).
        A = np.zeros((len(self.revolute_idx), self.n))
        for row, i in enumerate(self.revolute_idx):
            k = i
            while k >= 0:
                if self.revolute[k]:
                    A[row, k] = 1.0
                k = j[k].parent
        self.absolute_angle_matrix = A
        idx_q = np.array([x.idx_q for x in j])
        self._q_plain = idx_q[[not x.continuous for x in j]]
        self._v_plain = np.array([x.idx_v for x in j if not x.continuous], dtype=int)
        self._q_cos = idx_q[[x.continuous for x in j]]
        self._v_cont = np.array([x.idx_v for x in j if x.continuous], dtype=int)

    @property
    def joint_names(self) -> list[str]:
        return [x.name for x in self.joints]

    @property
    def joint_kinds(self) -> list[str]:
        return [x.kind for x in self.joints]

    def describe(self) -> str:
        """A short human-readable summary of the system."""
        rows = [f"{self.name}: {self.n} DoF, dt={self.dt}, g={self.gravity}"]
        w = max([16] + [len(x.name) for x in self.joints])  # the columns stay aligned for long names
        for i, x in enumerate(self.joints):
            act = f"actuated x{x.scale:g}" if x.actuated else "passive"
            d, f = self.friction.damping[i], self.friction.coulomb[i]
            fr = f", damping {d:g}, Coulomb {f:g}" if d or f else ""
            rows.append(f"  {x.name:<{w}} {x.kind:<9}{' (continuous)' if x.continuous else ''} {act}{fr}")
        return "\n".join(rows)

    # -- coordinates --------------------------------------------------------------------
    def to_pinocchio(self, q: np.ndarray) -> np.ndarray:
        """Minimal coordinates (..., n) -> Pinocchio configuration (..., nq)."""
        if not self.has_continuous:
            return q
        q = np.asarray(q, dtype=float)
        out = np.empty(q.shape[:-1] + (self._pin_nq,))
        out[..., self._q_plain] = q[..., self._v_plain]
        out[..., self._q_cos] = np.cos(q[..., self._v_cont])
        out[..., self._q_cos + 1] = np.sin(q[..., self._v_cont])
        return out

    def check_q(self, q, what: str = "q", single: bool = False) -> np.ndarray:
        """q as a float array of shape (..., n), or (n,) alone when ``single``; ShapeError otherwise."""
        q = np.asarray(q, dtype=float)
        if (q.shape != (self.n,)) if single else (q.shape[-1:] != (self.n,)):
            raise ShapeError(f"{what} must have {self.n} entries ({', '.join(self.joint_names)}), "
                             f"got shape {q.shape}")
        return q

    def check_initial(self, x, what: str = "q0", bound: float | None = None) -> np.ndarray:
        """An initial q or v given by the user (``what`` names it, e.g. ``--q0``): a float array
        of shape (n,) with finite entries (of magnitude at most ``bound`` if given), else a
        :class:`ShapeError` naming the joint and the value.  The one check of simulate's and
        lyapunov's --q0/--v0, so that a NaN is refused up front, not found at the first step."""
        x = self.check_q(x, what, single=True)
        for i in np.flatnonzero(~np.isfinite(x) | (np.abs(x) > (math.inf if bound is None else bound))):
            val = "NaN" if np.isnan(x[i]) else f"{x[i]:g}"
            why = ("NaN and inf cannot be simulated" if not np.isfinite(x[i])
                   else f"beyond {bound:g}, where the simulation counts as diverged")
            raise ShapeError(f"{what} has {val} for joint '{self.joints[i].name}' ({why}); "
                             f"give {self.n} finite number(s)")
        return x

    def wrap(self, q: np.ndarray) -> np.ndarray:
        """A copy of q (..., n) with the revolute coordinates wrapped to [-pi, pi); prismatic
        ones are left alone."""
        return self.wrap_in_place(np.array(q, dtype=float, copy=True))

    def wrap_in_place(self, q: np.ndarray) -> np.ndarray:
        """:meth:`wrap` overwriting the float array q (..., n) (no copy: the simulator's
        per-step path); returns q."""
        r = self.revolute_idx
        if q.ndim == 1:  # q[r]: numpy's fast path; q[..., r] costs a microsecond more
            q[r] = wrap_angle(q[r])
        else:
            q[..., r] = wrap_angle(q[..., r])
        return q

    def torques(self, action: np.ndarray) -> np.ndarray:
        """Clipped action(s) (..., n_actuators) -> joint torques (..., n)."""
        a = np.clip(action, -1.0, 1.0)
        return a @ self.actuation_matrix.T

    def absolute_angles(self, q: np.ndarray) -> np.ndarray:
        """Absolute angle of every revolute link, (..., n_revolute)."""
        return q @ self.absolute_angle_matrix.T

    # -- dynamics quantities (single state) ---------------------------------------------
    def _single(self, method: str, **arrays) -> list[np.ndarray]:
        """The arrays as float arrays of shape (n,), else a ShapeError naming ``method``'s
        argument (before Pinocchio could fail with a C++ message or a Boost.Python one)."""
        out = []
        for name, a in arrays.items():
            a = np.asarray(a, float)
            if a.shape != (self.n,):
                raise ShapeError(f"{self.name}: {method} expects {name} of shape ({self.n},) "
                                 f"({', '.join(self.joint_names)}), got shape {a.shape}")
            out.append(a)
        return out

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """M(q), symmetric (Pinocchio's CRBA fills the upper triangle only)."""
        q, = self._single("mass_matrix", q=q)
        M = pin.crba(self.model, self.data, self.to_pinocchio(q))
        return np.triu(M) + np.triu(M, 1).T

    def gravity_vector(self, q: np.ndarray) -> np.ndarray:
        """G(q) = dV/dq."""
        q, = self._single("gravity_vector", q=q)
        return pin.computeGeneralizedGravity(self.model, self.data, self.to_pinocchio(q)).copy()

    def nonlinear_effects(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """C(q, v) v + G(q)."""
        q, v = self._single("nonlinear_effects", q=q, v=v)
        return pin.nonLinearEffects(self.model, self.data, self.to_pinocchio(q), v).copy()

    def acceleration(self, q: np.ndarray, v: np.ndarray, tau: np.ndarray,
                     coulomb_smoothing: float = DEFAULT_COULOMB_SMOOTHING) -> np.ndarray:
        """Forward dynamics qdd = M^-1 (tau + tau_friction(v) - C v - G) by Pinocchio's ABA."""
        q, v, tau = self._single("acceleration", q=q, v=v, tau=tau)
        if self.has_friction:
            tau = tau + self.friction.torque(v, coulomb_smoothing)
        return pin.aba(self.model, self.data, self.to_pinocchio(q), v, tau).copy()

    def kinetic_energy(self, q, v) -> float:
        q, v = self._single("kinetic_energy", q=q, v=v)
        return float(pin.computeKineticEnergy(self.model, self.data, self.to_pinocchio(q), v))

    def potential_energy(self, q) -> float:
        """V(q) = -sum m_i g.c_i (zero with every centre of mass at the height of the origin)."""
        q, = self._single("potential_energy", q=q)
        return float(pin.computePotentialEnergy(self.model, self.data, self.to_pinocchio(q)))

    def energy(self, q, v) -> np.ndarray | float:
        """Total mechanical energy T + V, for one state (n,) or a batch (B, n)."""
        q = np.asarray(q, float)
        v = np.asarray(v, float)
        if q.ndim not in (1, 2) or q.shape[-1:] != (self.n,):
            raise ShapeError(f"{self.name}: energy expects q of shape ({self.n},) or (B, {self.n}) "
                             f"({', '.join(self.joint_names)}), got shape {q.shape}")
        if v.shape != q.shape:
            raise ShapeError(f"{self.name}: energy expects v of the shape of q {q.shape}, got shape {v.shape}")
        if q.ndim == 1:
            return self.kinetic_energy(q, v) + self.potential_energy(q)
        return np.array([self.kinetic_energy(a, b) + self.potential_energy(a) for a, b in zip(q, v)])

    def link_positions(self, q) -> np.ndarray:
        """World positions (n+1, 3): each joint origin, then the tip of the last link.

        The tip is taken as the point reflected from the joint through the last link's
        centre of mass (exact for uniform rods; for a point mass, its position).
        """
        q, = self._single("link_positions", q=q)
        pin.forwardKinematics(self.model, self.data, self.to_pinocchio(q))
        pts = [self.data.oMi[j + 1].translation.copy() for j in range(self.n)]
        last = self.data.oMi[self.n]
        com = last.act(self.model.inertias[self.n].lever)
        tip = com if np.allclose(self.model.inertias[self.n].inertia, 0) else 2 * com - last.translation
        return np.array([*pts, tip])


# -- loading ---------------------------------------------------------------------------
def resolve_urdf(name_or_path: str | Path) -> Path:
    """A path to a URDF, or the name of one of the paper's systems (``"acrobot"``)."""
    p = Path(name_or_path)
    if p.suffix == "" and (URDF_DIR / f"{p.name}.urdf").is_file():
        return URDF_DIR / f"{p.name}.urdf"
    return p


def example_robot_data_dir() -> Path:
    """The ``robots`` folder of the installed example-robot-data (a data-only cmeel package)."""
    for parent in Path(pin.__file__).resolve().parents:
        cand = parent / "share" / "example-robot-data" / "robots"
        if cand.is_dir():
            return cand
    raise FileNotFoundError("example-robot-data is not installed (pip install example-robot-data)")


def load_system(system: System | str | Path, **kwargs) -> System:
    """``system`` itself if it is a System, else ``System(resolve_urdf(system), **kwargs)``."""
    return system if isinstance(system, System) else System(resolve_urdf(system), **kwargs)
