"""Write the seven systems of the paper, and damped variants of three, as URDF files under physmbrl/urdf/

The constants are those of the paper's experiments as its published code sets them (the paper's
text states none; README.md, "Systems").  Conventions:
revolute joints rotate about +y, links extend along +z, so theta = 0 is upright and a
point at distance r along a link sits at joint + r * (sin theta, 0, cos theta).
The cart slides along +x.  ``<limit effort>`` is the actuation scale (0 = passive).
A ``<physmbrl>`` element (ignored by URDF parsers) carries what a URDF cannot say:
the time step and the gravity of the task.  The damped variants add
``<dynamics damping friction>`` to every joint (:data:`DAMPED`; see README.md, "Joint
friction"), chosen so that friction visibly matters within one 1000-step episode.

Run:  python scripts/make_urdfs.py   (rewrites physmbrl/urdf/*.urdf; ./urdf links there)
"""

from __future__ import annotations

from pathlib import Path

ROD_MASS = 0.1
ROD_LENGTH = 1.0
ROD_WIDTH = 0.04
CART_MASS = 1.0

SYSTEMS = {
    # name: (has_cart, n_rods, efforts per joint root->tip, dt, gravity, point_mass)
    "reacher": (False, 2, [0.1, 0.1], 0.02, 0.0, False),
    "pendulum": (False, 1, [2.0], 0.02, 9.8, True),
    "cartpole": (True, 1, [10.0, 0.0], 0.01, 9.8, False),
    "cart2pole": (True, 2, [10.0, 0.0, 0.0], 0.01, 9.8, False),
    "acrobot": (False, 2, [0.0, 1.75], 0.01, 9.8, False),
    "cart3pole": (True, 3, [10.0, 0.0, 0.0, 1.0], 0.01, 9.8, False),
    "acro3bot": (False, 3, [0.5, 0.0, 2.0], 0.01, 9.8, False),
}

# name: (base system, damping per joint root->tip, Coulomb friction per joint root->tip).
# pendulum (I = 1 kg m^2): amplitude decays as exp(-0.05 t), e^-1 over the 20 s episode, plus
#   4 f / (m g l) = 0.02 rad per swing of Coulomb loss;
# acrobot: the second link (I ~ 0.033 kg m^2) decays at ~0.075 /s, e^-0.75 over 10 s;
# cartpole: a cart at 2 m/s loses 1.2 N of its 10 N to friction; the pole decays at ~0.075 /s.
DAMPED = {
    "pendulum_damped": ("pendulum", [0.1], [0.05]),
    "acrobot_damped": ("acrobot", [0.005, 0.005], [0.0, 0.0]),
    "cartpole_damped": ("cartpole", [0.5, 0.005], [0.2, 0.0]),
}

COLORS = ["0.85 0.33 0.10 1", "0.00 0.45 0.74 1", "0.47 0.67 0.19 1"]


def _fmt(x: float) -> str:
    return repr(float(x))


def rod_link(name: str, mass: float, length: float, color: str) -> str:
    inertia = mass * length**2 / 12.0
    half = length / 2.0
    geom = f'<box size="{ROD_WIDTH} {ROD_WIDTH} {_fmt(length)}"/>'
    return f"""  <link name="{name}">
    <inertial>
      <origin xyz="0 0 {_fmt(half)}" rpy="0 0 0"/>
      <mass value="{_fmt(mass)}"/>
      <inertia ixx="{_fmt(inertia)}" ixy="0" ixz="0" iyy="{_fmt(inertia)}" iyz="0" izz="0"/>
    </inertial>
    <visual>
      <origin xyz="0 0 {_fmt(half)}" rpy="0 0 0"/>
      <geometry>{geom}</geometry>
      <material name="{name}_color"><color rgba="{color}"/></material>
    </visual>
    <collision>
      <origin xyz="0 0 {_fmt(half)}" rpy="0 0 0"/>
      <geometry>{geom}</geometry>
    </collision>
  </link>
"""


def point_mass_link(name: str, mass: float, length: float, color: str) -> str:
    """A massless rod with a point mass at its tip (the pendulum of the paper's code: M = m l^2)."""
    half = length / 2.0
    return f"""  <link name="{name}">
    <inertial>
      <origin xyz="0 0 {_fmt(length)}" rpy="0 0 0"/>
      <mass value="{_fmt(mass)}"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
    </inertial>
    <visual>
      <origin xyz="0 0 {_fmt(half)}" rpy="0 0 0"/>
      <geometry><box size="0.02 0.02 {_fmt(length)}"/></geometry>
      <material name="{name}_rod"><color rgba="0.5 0.5 0.5 1"/></material>
    </visual>
    <visual>
      <origin xyz="0 0 {_fmt(length)}" rpy="0 0 0"/>
      <geometry><sphere radius="0.08"/></geometry>
      <material name="{name}_color"><color rgba="{color}"/></material>
    </visual>
    <collision>
      <origin xyz="0 0 {_fmt(length)}" rpy="0 0 0"/>
      <geometry><sphere radius="0.08"/></geometry>
    </collision>
  </link>
"""


def cart_link() -> str:
    geom = '<box size="0.4 0.2 0.2"/>'
    return f"""  <link name="cart">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="{_fmt(CART_MASS)}"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry>{geom}</geometry>
      <material name="cart_color"><color rgba="0.3 0.3 0.3 1"/></material>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry>{geom}</geometry>
    </collision>
  </link>
  <link name="rail">
    <visual>
      <origin xyz="0 0 -0.12" rpy="0 0 0"/>
      <geometry><box size="4.0 0.05 0.02"/></geometry>
      <material name="rail_color"><color rgba="0.6 0.6 0.6 1"/></material>
    </visual>
  </link>
  <joint name="rail_mount" type="fixed">
    <parent link="world"/>
    <child link="rail"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
"""


def joint(name: str, kind: str, parent: str, child: str, z: float, effort: float,
          damping: float = 0.0, friction: float = 0.0) -> str:
    dynamics = (f'\n    <dynamics damping="{_fmt(damping)}" friction="{_fmt(friction)}"/>'
                if damping or friction else "")
    if kind == "prismatic":
        axis, lower, upper = "1 0 0", -100.0, 100.0
    else:
        axis, lower, upper = "0 1 0", -3.141592653589793, 3.141592653589793
    return f"""  <joint name="{name}" type="{kind}">
    <parent link="{parent}"/>
    <child link="{child}"/>
    <origin xyz="0 0 {_fmt(z)}" rpy="0 0 0"/>
    <axis xyz="{axis}"/>
    <limit lower="{_fmt(lower)}" upper="{_fmt(upper)}" effort="{_fmt(effort)}" velocity="1000.0"/>{dynamics}
  </joint>
"""


def make_urdf(name: str) -> str:
    base, damping, friction = DAMPED.get(name, (name, None, None))
    has_cart, n_rods, efforts, dt, gravity, point_mass = SYSTEMS[base]
    n_joints = n_rods + has_cart
    damping = list(damping or [0.0] * n_joints)
    friction = list(friction or [0.0] * n_joints)
    parts = [f'<?xml version="1.0"?>\n<!-- Generated by scripts/make_urdfs.py; constants and conventions: README.md, Systems. -->\n'
             f'<robot name="{name}">\n',
             f'  <physmbrl dt="{_fmt(dt)}" gravity="{_fmt(gravity)}"/>\n',
             '  <link name="world"/>\n']
    parent = "world"
    efforts = list(efforts)
    if has_cart:
        parts.append(cart_link())
        parts.append(joint("cart_slider", "prismatic", "world", "cart", 0.0, efforts.pop(0),
                           damping.pop(0), friction.pop(0)))
        parent = "cart"
    z = 0.0
    for i in range(n_rods):
        link = f"pole{i + 1}" if has_cart else f"link{i + 1}"
        maker = point_mass_link if point_mass else rod_link
        parts.append(maker(link, 1.0 if point_mass else ROD_MASS, ROD_LENGTH, COLORS[i % len(COLORS)]))
        parts.append(joint(f"{link}_joint", "revolute", parent, link, z, efforts[i], damping[i], friction[i]))
        parent, z = link, ROD_LENGTH
    parts.append("</robot>\n")
    return "".join(parts)


def main(argv=None) -> None:
    import argparse

    # No options; parsing still answers --help (and refuses stray arguments) before any file is rewritten.
    argparse.ArgumentParser(description=__doc__.split("\n\n")[0]).parse_args(argv)
    out = Path(__file__).resolve().parent.parent / "physmbrl" / "urdf"
    out.mkdir(exist_ok=True)
    for name in [*SYSTEMS, *DAMPED]:
        (out / f"{name}.urdf").write_text(make_urdf(name))
        print("wrote", out / f"{name}.urdf")


if __name__ == "__main__":
    main()
