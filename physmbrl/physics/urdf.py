"""The URDF's XML, read and checked before Pinocchio (urdfdom) parses it.

urdfdom fails on bad input with C++ errors on stderr and a message that names no joint, or
silently zeroes a link's inertia it cannot parse.  These checks read the same elements from the
XML first and raise :class:`~physmbrl.errors.URDFError` or :class:`~physmbrl.errors.PhysicsError`
naming the file, link or joint, attribute and value.  :class:`physmbrl.physics.system.System` calls
them at load; physics (the mass matrix, what Pinocchio loaded) is checked there.
"""

from __future__ import annotations

import math
import re
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from ..errors import PhysicsError, UnsupportedJointError, URDFError

SUPPORTED_JOINTS = "revolute, continuous and prismatic joints on a fixed base"
# URDF's joint types (urdfdom refuses any other), those physmbrl loads, and those that move.
URDF_JOINT_TYPES = ("revolute", "continuous", "prismatic", "fixed", "floating", "planar")
_LOADED_TYPES = "plus fixed joints"
MOVING_TYPES = ("revolute", "continuous", "prismatic")

# A number as urdfdom reads one: optional leading whitespace, nothing after it, no nan/inf.
_NUMBER = re.compile(r"\s*[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?")
INERTIA_RTOL = 1e-6  # of the largest principal moment: rounding in CAD exports, nothing more
# Magnitudes refused at load as not physical for a robot (a typo or a unit error): the largest
# values in example-robot-data's robots are a 116 kg link, 9.2 kg m^2 and an effort of 5e4, so
# these bounds are 7 or more orders of magnitude away from any real robot, yet far below where
# double precision breaks: energies m g l overflow near 1e308 (a 1e308 kg pendulum reported NaN
# energies), and a mass ratio of 1e12 between links already costs 12 of the 16 digits.
MAX_MASS = 1e12  # kg (about a mountain)
MAX_INERTIA = 1e12  # kg m^2, any entry of the tensor
MAX_EFFORT = 1e12  # N m or N, the actuation scale
MAX_LENGTH = 1e6  # m, any component of an <origin xyz> (a thousand kilometres)


def read_urdf_xml(path: Path) -> ET.Element:
    """The URDF's XML, with the checks urdfdom would otherwise fail on with C++ errors on stderr
    and a message that names no joint: the ``<robot>`` name, every joint's name, type, parent
    and child."""
    if not path.is_file():
        raise URDFError(f"URDF file not found or not a regular file: {path}")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as err:
        raise URDFError(f"malformed URDF {path}: {err}") from None
    if root.tag != "robot":
        raise URDFError(f"malformed URDF {path}: root element is <{root.tag}>, expected <robot>")
    if root.get("name") is None:
        raise URDFError(f"malformed URDF {path}: <robot> has no name attribute (urdfdom requires one)")
    for j in root.findall("joint"):  # urdfdom reads <robot>'s children only (not <transmission>'s)
        name, kind = j.get("name"), j.get("type")
        if name is None:
            raise URDFError(f"malformed URDF {path}: a <joint> has no name attribute")
        if kind is None:
            raise URDFError(f"{path}: joint '{name}' has no type attribute; physmbrl supports "
                            f"{SUPPORTED_JOINTS}, {_LOADED_TYPES}")
        if kind not in MOVING_TYPES and kind != "fixed":
            what = "" if kind in URDF_JOINT_TYPES else ", which is not a URDF joint type"
            raise UnsupportedJointError(
                f"{path}: joint '{name}' is of type '{kind}'{what}; "
                f"physmbrl supports {SUPPORTED_JOINTS}, {_LOADED_TYPES}")
        for tag in ("parent", "child"):
            if j.find(tag) is None or j.find(tag).get("link") is None:
                raise URDFError(f'malformed URDF {path}: joint \'{name}\' has no <{tag} link="..."/>')
    return root


def urdf_number(element: ET.Element, attr: str, at: str, error: type[URDFError] = PhysicsError,
                 missing: str = "urdfdom would zero the link's inertia") -> float:
    """``element``'s attribute ``attr`` as urdfdom would read it, else ``error`` (by default
    :class:`PhysicsError`); ``missing`` says why a missing attribute matters."""
    text = element.get(attr)
    if text is None:
        raise error(f"{at} <{element.tag}> has no {attr} attribute ({missing})")
    if not _NUMBER.fullmatch(text) or not math.isfinite(float(text)):  # 1e400 reads as inf
        raise error(f'{at} <{element.tag} {attr}="{text}">: {text!r} is not a finite number')
    return float(text)


def urdf_vector(element: ET.Element, attr: str, at: str,
                 error: type[URDFError] = PhysicsError) -> np.ndarray:
    text = element.get(attr)
    parts = [p for p in text.split(" ") if p]  # urdfdom splits on spaces only
    where = f'{at} <{element.tag} {attr}="{text}">:'
    if len(parts) != 3:
        raise error(f"{where} expected 3 finite numbers separated by spaces, got {len(parts)} value(s)")
    for p in parts:
        if not _NUMBER.fullmatch(p) or not math.isfinite(float(p)):
            raise error(f"{where} {p!r} is not a finite number")
    return np.array([float(p) for p in parts])


def _check_length(origin: ET.Element, key: str, xyz: np.ndarray, at: str, error: type[URDFError]) -> None:
    """An ``<origin xyz>`` within :data:`MAX_LENGTH` (``rpy`` is an angle: any finite value)."""
    if key == "xyz" and np.abs(xyz).max() > MAX_LENGTH:
        raise error(f'{at} <origin xyz="{origin.get(key)}">: {np.abs(xyz).max():g} m is not a robot\'s '
                    f"dimension (physmbrl refuses more than {MAX_LENGTH:g} m; check the units)")


def check_inertials(root: ET.Element, path: Path, unphysical: str = "refuse") -> dict[str, float]:
    """Every link's ``<inertial>``, read from the XML: refuses what urdfdom would zero or what is
    not physical (with ``unphysical="warn"``, a tensor that is not positive semi-definite or
    breaks the triangle inequality only warns: some published robot URDFs have such links).
    Returns each link's mass [kg] (0 without an ``<inertial>``)."""
    def refuse(msg: str) -> None:
        hint = "; fix the URDF, or load it with System(..., unphysical_inertia='warn') to go on anyway"
        if unphysical == "warn":
            warnings.warn(msg, stacklevel=4)
        else:
            raise PhysicsError(msg + hint)

    masses: dict[str, float] = {}
    for link in root.findall("link"):
        name = link.get("name")
        masses[name] = 0.0
        for inertial in link.findall("inertial"):
            at = f"{path}: link '{name}': <inertial>"
            origin = inertial.find("origin")
            if origin is not None:
                for key in ("xyz", "rpy"):
                    if origin.get(key) is not None:
                        _check_length(origin, key, urdf_vector(origin, key, at), at, PhysicsError)
            mass = inertial.find("mass")
            if mass is None:
                raise PhysicsError(f"{at} has no <mass> element (urdfdom would zero the link's inertia)")
            m = urdf_number(mass, "value", at)
            if m < 0:
                raise PhysicsError(f'{at} <mass value="{mass.get("value")}">: the mass is negative')
            if m > MAX_MASS:
                raise PhysicsError(f'{at} <mass value="{mass.get("value")}">: {m:g} kg is not a robot '
                                   f"link's mass (physmbrl refuses more than {MAX_MASS:g} kg; check the units)")
            tensor = inertial.find("inertia")
            if tensor is None:
                raise PhysicsError(f"{at} has no <inertia> element (urdfdom would zero the link's inertia)")
            v = {k: urdf_number(tensor, k, at) for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")}
            for k, x in v.items():
                if abs(x) > MAX_INERTIA:
                    raise PhysicsError(f'{at} <inertia {k}="{tensor.get(k)}">: {x:g} kg m^2 is not a robot '
                                       f"link's inertia (physmbrl refuses more than {MAX_INERTIA:g} kg m^2; "
                                       "check the units)")
            I = np.array([[v["ixx"], v["ixy"], v["ixz"]],
                          [v["ixy"], v["iyy"], v["iyz"]],
                          [v["ixz"], v["iyz"], v["izz"]]])
            lam = np.linalg.eigvalsh(I)  # ascending principal moments
            tol = INERTIA_RTOL * np.abs(lam).max()
            moments = ", ".join(f"{x:.6g}" for x in lam)
            if lam[0] < -tol:
                refuse(f"{at} <inertia> is not positive semi-definite: principal moments "
                                   f"{moments} kg m^2 (ixx={v['ixx']:g}, iyy={v['iyy']:g}, izz={v['izz']:g}, "
                                   f"ixy={v['ixy']:g}, ixz={v['ixz']:g}, iyz={v['iyz']:g})")
            elif lam[0] + lam[1] < lam[2] - tol:
                refuse(f"{at} <inertia> violates the triangle inequality of its principal "
                                   f"moments ({lam[0]:.6g} + {lam[1]:.6g} < {lam[2]:.6g} kg m^2): no rigid "
                                   f"body has this inertia (ixx={v['ixx']:g}, iyy={v['iyy']:g}, "
                                   f"izz={v['izz']:g}, ixy={v['ixy']:g}, ixz={v['ixz']:g}, iyz={v['iyz']:g})")
            masses[name] += m
    return masses


def check_joint_dynamics(root: ET.Element, path: Path) -> None:
    """Every joint's ``<dynamics damping friction>``: finite, non-negative numbers (else
    :class:`PhysicsError` naming the joint; before urdfdom prints its own, vaguer errors)."""
    for j in root.iter("joint"):
        dyn = j.find("dynamics")
        if dyn is None:
            continue
        at = f"{path}: joint '{j.get('name')}':"
        for attr in ("damping", "friction"):
            if dyn.get(attr) is not None and urdf_number(dyn, attr, at) < 0:
                raise PhysicsError(f'{at} <dynamics {attr}="{dyn.get(attr)}"> is negative; '
                                   "friction coefficients must be >= 0 (they dissipate energy)")


def check_joints(root: ET.Element, path: Path) -> None:
    """Every joint's ``<origin>``, ``<axis>`` and ``<limit>`` as urdfdom and Pinocchio read them
    (else :class:`URDFError` naming the joint; urdfdom would print C++ errors and refuse the file
    without naming it, Pinocchio would name neither).  The axis of a moving joint must be a
    direction: Pinocchio normalises it, and a zero one moves nothing."""
    for j in root.findall("joint"):
        name, kind = j.get("name"), j.get("type")
        at = f"{path}: joint '{name}':"
        origin = j.find("origin")
        if origin is not None:
            for key in ("xyz", "rpy"):
                if origin.get(key) is not None:
                    _check_length(origin, key, urdf_vector(origin, key, at, URDFError), at, URDFError)
        axis = j.find("axis")
        if kind in MOVING_TYPES and axis is not None:  # no <axis> at all is URDF's default, +x
            text = axis.get("xyz")
            if text is None:
                raise URDFError(f"{at} <axis> has no xyz attribute (urdfdom would make the axis zero); "
                                f"give the {kind} joint's direction, e.g. <axis xyz=\"0 1 0\"/>")
            a = urdf_vector(axis, "xyz", at, URDFError)
            norm2 = float(a @ a)
            if norm2 == 0.0 and not a.any():
                raise URDFError(f'{at} <axis xyz="{text}"> is the zero vector: a {kind} joint needs '
                                "a non-zero axis (e.g. 0 1 0)")
            if not 0.0 < norm2 < math.inf:  # e.g. 1e-200: Pinocchio cannot normalise it
                raise URDFError(f'{at} <axis xyz="{text}"> cannot be normalised in double precision '
                                f"(squared length {norm2:g}); write it as a unit vector")
        limit = j.find("limit")
        if limit is None:
            if kind in MOVING_TYPES:  # urdfdom requires it (revolute, prismatic); Pinocchio gives inf
                raise URDFError(f"{at} the {kind} joint has no <limit> element; add <limit effort=\"...\" "
                                "velocity=\"...\"/>: physmbrl reads the actuation scale from effort "
                                "(0 = passive)")
            continue
        for attr in ("lower", "upper", "effort", "velocity"):  # urdfdom parses them on every joint
            if attr in ("lower", "upper") and limit.get(attr) is None:
                continue  # optional, 0 by default
            why = ("urdfdom requires it; it is physmbrl's actuation scale, 0 = passive" if attr == "effort"
                   else "urdfdom requires it")
            x = urdf_number(limit, attr, at, URDFError, why)
            if kind in MOVING_TYPES and attr == "effort" and x < 0:
                raise URDFError(f'{at} <limit effort="{limit.get(attr)}"> is negative; use a '
                                "non-negative actuation scale (0 = passive)")
            if kind in MOVING_TYPES and attr == "effort" and x > MAX_EFFORT:
                raise URDFError(f'{at} <limit effort="{limit.get(attr)}">: {x:g} is not a physical '
                                f"actuation scale (physmbrl refuses more than {MAX_EFFORT:g} N m or N; "
                                "0 = passive)")
            if kind in MOVING_TYPES and attr == "velocity" and x < 0:
                raise URDFError(f'{at} <limit velocity="{limit.get(attr)}"> is negative; '
                                "a velocity limit must be >= 0 (Pinocchio refuses it)")


def moving_ancestors(root: ET.Element) -> dict[str, str]:
    """Link name -> the name of the nearest non-fixed joint above it (``"universe"`` for the
    links fixed to the root): the Pinocchio joint whose body the link's inertia is merged into."""
    parent = {j.find("child").get("link"): j for j in root.findall("joint")
              if j.find("child") is not None and j.find("parent") is not None}
    out: dict[str, str] = {}
    for link in root.findall("link"):
        name, seen = link.get("name"), set()
        k = name
        while k in parent and k not in seen:
            seen.add(k)
            j = parent[k]
            if j.get("type") != "fixed":
                out[name] = j.get("name")
                break
            k = j.find("parent").get("link")
        else:
            out[name] = "universe"
    return out
