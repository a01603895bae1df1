"""A rigid-body system: a URDF loaded into Pinocchio, plus what the tasks need to know.

One :class:`System` flows from the URDF to the simulator, the symbolic step, the learned
models, the analysis and the viewer; nothing downstream re-derives facts by name.

Coordinates.  physmbrl uses *minimal* coordinates: one position ``q[i]`` and one velocity
``v[i]`` per degree of freedom (``n = model.nv``).  For revolute and prismatic joints this
is Pinocchio's configuration itself.  Continuous (unbounded revolute) joints, which
Pinocchio stores as ``(cos q, sin q)``, are supported: :meth:`System.to_pinocchio`
converts.  Floating, planar, spherical and other multi-DoF joints are refused.

Angles.  Revolute coordinates are kept in [-pi, pi) by :func:`wrap_angle`, the one angle
wrap of the package (the simulator after each step, the analysis on its trajectories).

Loading.  :func:`load_system` takes a System, a path to a URDF, or the name of one of the
paper's systems in ``urdf/`` (:data:`PAPER_SYSTEMS`, see README.md, Systems).
"""

from __future__ import annotations

import math
import warnings
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from .errors import ShapeError, UnsupportedJointError, URDFError
from .paper import SYSTEMS as PAPER_SYSTEMS  # re-exported; the paper's facts live in physmbrl.paper

DEFAULT_DT = 0.01
DEFAULT_GRAVITY = 9.81
URDF_DIR = Path(__file__).resolve().parent.parent / "urdf"

# Pinocchio joint models of one degree of freedom that physmbrl simulates.
_REVOLUTE = {"JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned"}
_CONTINUOUS = {"JointModelRUBX", "JointModelRUBY", "JointModelRUBZ",
               "JointModelRevoluteUnboundedUnaligned"}
_PRISMATIC = {"JointModelPX", "JointModelPY", "JointModelPZ", "JointModelPrismaticUnaligned"}
SUPPORTED_JOINTS = "revolute, continuous and prismatic joints on a fixed base"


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


def _read_urdf_xml(path: Path) -> ET.Element:
    if not path.is_file():
        raise URDFError(f"URDF file not found: {path}")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as err:
        raise URDFError(f"malformed URDF {path}: {err}") from None
    if root.tag != "robot":
        raise URDFError(f"malformed URDF {path}: root element is <{root.tag}>, expected <robot>")
    for j in root.iter("joint"):
        kind = j.get("type")
        if kind in ("floating", "planar"):
            raise UnsupportedJointError(
                f"{path}: joint '{j.get('name')}' is of type '{kind}'; "
                f"physmbrl supports {SUPPORTED_JOINTS}")
    return root


class System:
    """A URDF as a Pinocchio model with joint kinds, actuation, gravity and time step.

    Parameters
    ----------
    urdf : path to the URDF file.
    gravity : magnitude of gravity along -z.  Default: the ``gravity`` attribute of the
        URDF's ``<physmbrl>`` element if present, else 9.81.
    dt : control time step.  Default: the ``dt`` attribute of ``<physmbrl>``, else 0.01.
    """

    def __init__(self, urdf: str | Path, gravity: float | None = None, dt: float | None = None):
        self.path = Path(urdf)
        root = _read_urdf_xml(self.path)
        meta = root.find("physmbrl")
        meta = {} if meta is None else meta.attrib
        self.name = root.get("name") or self.path.stem
        try:
            self.model = pin.buildModelFromUrdf(str(self.path))
        except Exception as err:  # Pinocchio raises ValueError/RuntimeError with C++ text
            raise URDFError(f"Pinocchio could not load {self.path}: {err}") from None
        self.gravity = float(gravity if gravity is not None else meta.get("gravity", DEFAULT_GRAVITY))
        self.dt = float(dt if dt is not None else meta.get("dt", DEFAULT_DT))
        if not (self.dt > 0 and math.isfinite(self.dt)):
            raise URDFError(f"{self.path}: time step dt must be positive, got {self.dt}")
        self.model.gravity.linear = np.array([0.0, 0.0, -self.gravity])
        self.data = self.model.createData()
        self.joints = self._read_joints()
        self.n = len(self.joints)
        if np.any(self.model.damping != 0) or np.any(self.model.friction != 0):
            warnings.warn(f"{self.path}: joint damping/friction in the URDF is ignored "
                          "(physmbrl simulates frictionless rigid bodies, as the paper)", stacklevel=2)
        if self.n == 0:
            raise URDFError(f"{self.path}: the URDF has no movable joint")
        self._build_index_arrays()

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
        for x in self.joints:
            act = f"actuated x{x.scale:g}" if x.actuated else "passive"
            rows.append(f"  {x.name:<16} {x.kind:<9}{' (continuous)' if x.continuous else ''} {act}")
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

    def check_q(self, q, what: str = "q") -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape[-1:] != (self.n,):
            raise ShapeError(f"{what} must have {self.n} entries ({', '.join(self.joint_names)}), "
                             f"got shape {q.shape}")
        return q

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
    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """M(q), symmetric (Pinocchio's CRBA fills the upper triangle only)."""
        M = pin.crba(self.model, self.data, self.to_pinocchio(np.asarray(q, float)))
        return np.triu(M) + np.triu(M, 1).T

    def gravity_vector(self, q: np.ndarray) -> np.ndarray:
        """G(q) = dV/dq."""
        return pin.computeGeneralizedGravity(self.model, self.data, self.to_pinocchio(np.asarray(q, float))).copy()

    def nonlinear_effects(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """C(q, v) v + G(q)."""
        return pin.nonLinearEffects(self.model, self.data, self.to_pinocchio(np.asarray(q, float)),
                                    np.asarray(v, float)).copy()

    def acceleration(self, q: np.ndarray, v: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Forward dynamics qdd = M^-1 (tau - C v - G) by Pinocchio's ABA."""
        return pin.aba(self.model, self.data, self.to_pinocchio(np.asarray(q, float)),
                       np.asarray(v, float), np.asarray(tau, float)).copy()

    def kinetic_energy(self, q, v) -> float:
        return float(pin.computeKineticEnergy(self.model, self.data, self.to_pinocchio(np.asarray(q, float)),
                                              np.asarray(v, float)))

    def potential_energy(self, q) -> float:
        """V(q) = -sum m_i g.c_i (zero with every centre of mass at the height of the origin)."""
        return float(pin.computePotentialEnergy(self.model, self.data, self.to_pinocchio(np.asarray(q, float))))

    def energy(self, q, v) -> np.ndarray | float:
        """Total mechanical energy T + V, for one state (n,) or a batch (B, n)."""
        q = np.asarray(q, float)
        v = np.asarray(v, float)
        if q.ndim == 1:
            return self.kinetic_energy(q, v) + self.potential_energy(q)
        return np.array([self.kinetic_energy(a, b) + self.potential_energy(a) for a, b in zip(q, v)])

    def link_positions(self, q) -> np.ndarray:
        """World positions (n+1, 3): each joint origin, then the tip of the last link.

        The tip is taken as the point reflected from the joint through the last link's
        centre of mass (exact for uniform rods; for a point mass, its position).
        """
        qp = self.to_pinocchio(np.asarray(q, float))
        pin.forwardKinematics(self.model, self.data, qp)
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
