"""Physics checked at load: bad inertials, massless moving links, joints urdfdom would refuse
without naming them, unknown system names, ignored URDF elements, gravity and dt, and the
environments' call order.

The bad URDFs are urdf/pendulum.urdf with one value edited (a point mass of 1 kg at 1 m
below a revolute joint about y), or small trees written here.
"""

import math
import warnings
from pathlib import Path

import numpy as np
import pytest

from physmbrl import paper
from physmbrl.env import PhysmbrlEnv, PhysmbrlVectorEnv
from physmbrl.errors import PhysicsError, UnsupportedJointError, URDFError
from physmbrl.physics.sim import Simulator
from physmbrl.physics.system import URDF_DIR, System, bundled_systems, example_robot_data_dir, load_system

PENDULUM = (URDF_DIR / "pendulum.urdf").read_text()
INERTIAL_ORIGIN = '<origin xyz="0 0 1.0" rpy="0 0 0"/>\n      <mass'
MASS = '<mass value="1.0"/>'
INERTIA = '<inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>'
REVOLUTE = 'type="revolute"'
AXIS = '<axis xyz="0 1 0"/>'
LIMIT = '<limit lower="-3.141592653589793" upper="3.141592653589793" effort="2.0" velocity="1000.0"/>'


def edited(tmp_path: Path, old: str, new: str, name: str = "bad.urdf") -> Path:
    assert PENDULUM.count(old) == 1, old
    p = tmp_path / name
    p.write_text(PENDULUM.replace(old, new))
    return p


def load_quietly(path, **kw) -> System:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return System(path, **kw)


# -- the inertial, read from the XML ------------------------------------------------------
@pytest.mark.parametrize("old, new, named", [
    ('ixx="0"', 'ixx="abc"', '<inertia ixx="abc">'),          # urdfdom zeroes the inertia, keeps the mass
    (MASS, '<mass value="abc"/>', '<mass value="abc">'),      # urdfdom zeroes the whole inertial
    (MASS, '<mass value="nan"/>', '<mass value="nan">'),
    (MASS, '<mass value="inf"/>', '<mass value="inf">'),
    ('izz="0"', 'izz="1e400"', '<inertia izz="1e400">'),       # overflows to inf
    ('iyz="0"', 'iyz="0.5 "', '<inertia iyz="0.5 ">'),         # urdfdom refuses trailing blanks
    (INERTIAL_ORIGIN, INERTIAL_ORIGIN.replace("0 0 1.0", "0 0 abc"), '<origin xyz="0 0 abc">'),
    (INERTIAL_ORIGIN, INERTIAL_ORIGIN.replace('rpy="0 0 0"', 'rpy="0 nan 0"'), '<origin rpy="0 nan 0">'),
    (INERTIAL_ORIGIN, INERTIAL_ORIGIN.replace("0 0 1.0", "0 1.0"), '<origin xyz="0 1.0">'),
])
def test_unparsable_or_non_finite_inertial_value_names_link_and_value(tmp_path, old, new, named):
    with pytest.raises(PhysicsError) as err:
        System(edited(tmp_path, old, new))
    msg = str(err.value)
    assert "link 'link1'" in msg and named in msg, msg
    assert isinstance(err.value, ValueError) and isinstance(err.value, URDFError)


@pytest.mark.parametrize("old, new, named", [
    (MASS, "", "has no <mass> element"),
    (INERTIA, "", "has no <inertia> element"),
    (MASS, "<mass/>", "<mass> has no value attribute"),
    ('ixx="0" ', "", "<inertia> has no ixx attribute"),
])
def test_incomplete_inertial_names_link(tmp_path, old, new, named):
    with pytest.raises(PhysicsError, match="link 'link1'") as err:
        System(edited(tmp_path, old, new))
    assert named in str(err.value)


def test_negative_mass_is_refused(tmp_path):
    with pytest.raises(PhysicsError, match=r"""link 'link1': <inertial> <mass value="-1.0">: the mass is negative"""):
        System(edited(tmp_path, MASS, '<mass value="-1.0"/>'))


def test_inertia_not_positive_semi_definite_is_refused(tmp_path):
    bad = '<inertia ixx="0.01" ixy="0.02" ixz="0" iyy="0.01" iyz="0" izz="0.01"/>'  # moments -0.01, 0.01, 0.03
    with pytest.raises(PhysicsError, match=r"link 'link1'.*not positive semi-definite.*-0\.01, 0\.01, 0\.03"):
        System(edited(tmp_path, INERTIA, bad))


def test_inertia_violating_the_triangle_inequality_is_refused(tmp_path):
    bad = '<inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.05"/>'
    with pytest.raises(PhysicsError, match=r"link 'link1'.*triangle inequality.*0\.01 \+ 0\.01 < 0\.05"):
        System(edited(tmp_path, INERTIA, bad))


def test_triangle_inequality_has_a_rounding_tolerance(tmp_path):
    """A thin rod (I, I, 0) sits on the boundary; CAD rounding just past it still loads."""
    ok = '<inertia ixx="0.0833333" ixy="0" ixz="0" iyy="0.0833333" iyz="0" izz="0.08333333333"/>'
    s = System(edited(tmp_path, INERTIA, ok))
    assert s.mass_matrix([0.0])[0, 0] == pytest.approx(1.0 + 0.0833333)


def test_inertial_that_urdfdom_zeroes_after_the_xml_check_is_caught(tmp_path):
    """A literal tab between vector components: the XML parser normalises it to a space,
    urdfdom does not and zeroes the inertial ("Could not parse inertial element").  The
    comparison of what Pinocchio loaded with the XML refuses it, naming the link."""
    p = edited(tmp_path, INERTIAL_ORIGIN, INERTIAL_ORIGIN.replace("0 0 1.0", "0\t0\t1.0"))
    with pytest.raises(PhysicsError, match=r"could not parse the <inertial> of link\(s\) 'link1'.*0 kg.*1 kg"):
        System(p)


# -- the mass matrix ---------------------------------------------------------------------------
def test_massless_moving_link_is_named_at_load(tmp_path):
    """Today's failure mode was "state became non-finite" at the first step."""
    with pytest.raises(PhysicsError, match=r"joint 'link1_joint' moves link 'link1' with no mass: "
                                           r"the mass matrix is singular"):
        System(edited(tmp_path, MASS, '<mass value="0"/>'))


def test_point_mass_on_the_joint_axis_is_named_at_load(tmp_path):
    p = edited(tmp_path, INERTIAL_ORIGIN, INERTIAL_ORIGIN.replace("0 0 1.0", "0 1.0 0"))  # on the y axis
    with pytest.raises(PhysicsError, match=r"joint 'link1_joint' moves link 'link1' with 1 kg but no "
                                           r"inertia about the joint's axis"):
        System(p)


def _tree(tmp_path, links, joints, name="tree.urdf"):
    body = "".join(links) + "".join(joints)
    p = tmp_path / name
    p.write_text(f'<?xml version="1.0"?><robot name="tree"><link name="world"/>{body}</robot>')
    return p


def _link(name, mass=None, z=0.5, inertia=0.01):
    if mass is None:
        return f'<link name="{name}"/>'
    return (f'<link name="{name}"><inertial><origin xyz="0 0 {z}"/><mass value="{mass}"/>'
            f'<inertia ixx="{inertia}" ixy="0" ixz="0" iyy="{inertia}" iyz="0" izz="{inertia}"/></inertial></link>')


def _joint(name, parent, child, kind="revolute", z=0.0, axis="0 1 0"):
    limit = '<limit lower="-100" upper="100" effort="1" velocity="10"/>' if kind != "fixed" else ""
    return (f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
            f'<origin xyz="0 0 {z}"/><axis xyz="{axis}"/>{limit}</joint>')


def test_massless_subtree_names_every_link_of_it(tmp_path):
    p = _tree(tmp_path, [_link("a", 1.0), _link("b"), _link("c")],
              [_joint("j1", "world", "a"), _joint("j2", "a", "b", z=1.0), _joint("j3", "b", "c", z=1.0)])
    with pytest.raises(PhysicsError, match=r"joint 'j2' moves links 'b', 'c' with no mass"):
        System(p)


def test_singular_coupling_names_the_joints(tmp_path):
    """Two revolute joints about the same axis through the same point, the first link
    massless: each joint alone moves the rod, together they move nothing independently."""
    p = _tree(tmp_path, [_link("a"), _link("b", 1.0)],
              [_joint("j1", "world", "a"), _joint("j2", "a", "b")])
    with pytest.raises(PhysicsError, match=r"mass matrix is singular: joints 'j1', 'j2' move no independent "
                                           r"inertia \(check the <mass> and <inertia> of link\(s\) 'a', 'b'\)"):
        System(p)


def test_massless_links_that_keep_the_mass_matrix_definite_load(tmp_path):
    """A massless fixed frame, a massless cart under a pole, and a massless intermediate
    link whose child (attached by a fixed joint) carries the mass."""
    p = _tree(tmp_path,
              [_link("frame"), _link("cart"), _link("pole", 0.1), _link("arm"), _link("bob", 0.2)],
              [_joint("mount", "world", "frame", "fixed"),
               _joint("slider", "frame", "cart", "prismatic", axis="1 0 0"),
               _joint("hinge", "cart", "pole"),
               _joint("shoulder", "pole", "arm", z=1.0),
               _joint("weld", "arm", "bob", "fixed", z=0.5)])
    s = System(p)
    assert s.joint_names == ["slider", "hinge", "shoulder"]
    assert np.linalg.eigvalsh(s.mass_matrix([0.3, 0.5, -0.7]))[0] > 0


def test_shipped_urdfs_load_without_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the paper's +-pi ranges and +-100 m rails are not warned about
        for name in paper.SYSTEMS:
            System(URDF_DIR / f"{name}.urdf")


@pytest.mark.parametrize("urdf, n", [
    ("double_pendulum_description/urdf/double_pendulum.urdf", 2),
    ("double_pendulum_description/urdf/double_pendulum_continuous.urdf", 2),
    ("ur_description/urdf/ur5_robot.urdf", 6),
    ("ur_description/urdf/ur5_gripper.urdf", 6),
    ("panda_description/urdf/panda.urdf", 9),
    ("baxter_description/urdf/baxter.urdf", 19),
    ("solo_description/robots/solo.urdf", 8),
])
def test_example_robot_data_robots_load(urdf, n, capfd):
    s = load_quietly(example_robot_data_dir() / urdf)
    assert s.n == n == s.model.nv
    assert capfd.readouterr().err == ""  # nothing from urdfdom


def test_legged_robot_loads_with_its_root_link_fixed_to_the_world():
    """URDF declares no floating base: solo's base link is welded to the world (README, Systems)."""
    s = load_quietly(example_robot_data_dir() / "solo_description" / "robots" / "solo.urdf")
    assert s.model.nq == s.model.nv == 8 and s.joint_kinds == ["revolute"] * 8
    assert s.model.names[s.model.frames[s.model.getFrameId("base_link")].parentJoint] == "universe"


def test_romeo_finger_without_mass_is_named(tmp_path):
    """A real robot with massless moving fingers (example-robot-data's Romeo)."""
    p = example_robot_data_dir() / "romeo_description" / "urdf" / "romeo.urdf"
    with pytest.raises(PhysicsError, match=r"joint '\w*Finger\w*' moves links '\w*Finger\w*Link'.* with no mass"):
        load_quietly(p)


# -- joints, read from the XML before urdfdom prints C++ errors and names no joint ---------------
def refused(tmp_path, capfd, *edits, error=URDFError) -> str:
    """The message of loading pendulum.urdf with ``edits`` (old, new, old, new...); asserts it is
    one line naming the file and the joint, and that urdfdom printed nothing on stderr."""
    text = PENDULUM
    for old, new in zip(edits[::2], edits[1::2]):
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    p = tmp_path / "bad.urdf"
    p.write_text(text)
    with pytest.raises(error) as err:
        System(p)
    msg = str(err.value)
    assert "\n" not in msg and str(p) in msg, msg
    assert capfd.readouterr().err == ""
    return msg


@pytest.mark.parametrize("kind, what", [("spherical", ", which is not a URDF joint type"),
                                        ("bogus", ", which is not a URDF joint type"), ("planar", "")],
                         ids=["spherical", "bogus", "planar"])
def test_unsupported_joint_type_names_the_joint_its_type_and_the_supported_types(tmp_path, capfd, kind, what):
    msg = refused(tmp_path, capfd, REVOLUTE, f'type="{kind}"', error=UnsupportedJointError)
    assert f"joint 'link1_joint' is of type '{kind}'{what}; physmbrl supports revolute, continuous and " \
           "prismatic joints on a fixed base, plus fixed joints" in msg, msg


@pytest.mark.parametrize("old, new, named", [
    (f" {REVOLUTE}", "", "joint 'link1_joint' has no type attribute"),
    ('effort="2.0"', 'effort="abc"', """joint 'link1_joint': <limit effort="abc">: 'abc' is not a finite number"""),
    ('effort="2.0"', 'effort="nan"', """joint 'link1_joint': <limit effort="nan">: 'nan' is not a finite number"""),
    ('effort="2.0" ', "", "joint 'link1_joint': <limit> has no effort attribute (urdfdom requires it; "
                          "it is physmbrl's actuation scale, 0 = passive)"),
    ('effort="2.0"', 'effort="-1"', """joint 'link1_joint': <limit effort="-1"> is negative; use a """
                                    "non-negative actuation scale (0 = passive)"),  # was Pinocchio's min/max_effort
    ('velocity="1000.0"', 'velocity="fast"', """joint 'link1_joint': <limit velocity="fast">: 'fast' is not"""),
    (' velocity="1000.0"', "", "joint 'link1_joint': <limit> has no velocity attribute"),
    ('velocity="1000.0"', 'velocity="-1"', """joint 'link1_joint': <limit velocity="-1"> is negative"""),
    ('lower="-3.141592653589793"', 'lower="-pi"', """<limit lower="-pi">: '-pi' is not a finite number"""),
    (LIMIT, "", "joint 'link1_joint': the revolute joint has no <limit> element"),
    ('<origin xyz="0 0 0.0" rpy="0 0 0"/>\n    <axis', '<origin xyz="0 0 zero" rpy="0 0 0"/>\n    <axis',
     """joint 'link1_joint': <origin xyz="0 0 zero">: 'zero' is not a finite number"""),
    ('<child link="link1"/>', "", """joint 'link1_joint' has no <child link="..."/>"""),
], ids=["no-type", "effort-abc", "effort-nan", "no-effort", "negative-effort", "velocity-fast", "no-velocity",
        "negative-velocity", "lower-pi", "no-limit", "origin-zero", "no-child"])
def test_joint_urdfdom_would_refuse_is_named(tmp_path, capfd, old, new, named):
    """Today urdfdom prints 'Error: ... at line 600 in .../joint.cpp' and the message is only
    '... does not contain a valid URDF model' (or Pinocchio's, naming no joint)."""
    msg = refused(tmp_path, capfd, old, new)
    assert named in msg, msg


def test_continuous_joint_without_limit_is_named(tmp_path, capfd):
    """urdfdom accepts it, Pinocchio gives it an infinite effort (example-robot-data's TIAGo dual)."""
    msg = refused(tmp_path, capfd, REVOLUTE, 'type="continuous"', LIMIT, "")
    assert "joint 'link1_joint': the continuous joint has no <limit> element" in msg, msg


@pytest.mark.parametrize("kind", ["revolute", "continuous"])
@pytest.mark.parametrize("axis, named", [
    ('<axis xyz="0 0 0"/>', '<axis xyz="0 0 0"> is the zero vector: a {kind} joint needs a non-zero axis'),
    ("<axis/>", "<axis> has no xyz attribute (urdfdom would make the axis zero)"),
    ('<axis xyz="0 nan 0"/>', """<axis xyz="0 nan 0">: 'nan' is not a finite number"""),
    ('<axis xyz="0 1e-200 0"/>', '<axis xyz="0 1e-200 0"> cannot be normalised in double precision'),
], ids=["zero", "no-xyz", "nan", "underflow"])
def test_zero_or_non_finite_axis_is_named_not_blamed_on_the_mass(tmp_path, capfd, kind, axis, named):
    """A zero axis used to be reported as the link's mass lying on the joint's axis."""
    msg = refused(tmp_path, capfd, REVOLUTE, f'type="{kind}"', AXIS, axis)
    assert f"joint 'link1_joint': {named.format(kind=kind)}" in msg and "inertia" not in msg, msg


def test_prismatic_zero_axis_is_named(tmp_path, capfd):
    msg = refused(tmp_path, capfd, REVOLUTE, 'type="prismatic"', AXIS, '<axis xyz="0 0 0"/>')
    assert "joint 'link1_joint': <axis xyz=\"0 0 0\"> is the zero vector: a prismatic joint" in msg, msg


def test_fixed_joint_limit_is_parsed_as_urdfdom_does(tmp_path, capfd):
    """urdfdom parses <limit> on a fixed joint too (a non-number is refused); Pinocchio ignores
    its values (a negative effort loads, as before)."""
    weld = ('<link name="tip"/><joint name="weld" type="fixed"><parent link="link1"/><child link="tip"/>'
            '<axis xyz="0 0 0"/><limit effort="{}" velocity="1"/></joint></robot>')
    msg = refused(tmp_path, capfd, "</robot>", weld.format("abc"))
    assert """joint 'weld': <limit effort="abc">: 'abc' is not a finite number""" in msg, msg
    p = tmp_path / "weld.urdf"
    p.write_text(PENDULUM.replace("</robot>", weld.format("-1")))
    assert System(p).joint_names == ["link1_joint"]


def test_robot_without_a_name_is_named(tmp_path, capfd):
    """example-robot-data's ur3.urdf: urdfdom prints 'No name given for the robot.'"""
    msg = refused(tmp_path, capfd, '<robot name="pendulum">', "<robot>")
    assert "<robot> has no name attribute" in msg, msg


# -- names and paths -------------------------------------------------------------------------
def test_unknown_system_name_lists_the_bundled_systems():
    with pytest.raises(URDFError) as err:
        load_system("acroboot")
    msg = str(err.value)
    assert msg.startswith("URDF file not found: acroboot, and no bundled system has that name "
                          "(did you mean 'acrobot'?); bundled systems: acro3bot, acrobot, "), msg
    assert set(paper.SYSTEMS) <= set(bundled_systems()) and "pendulum_damped" in bundled_systems()
    assert msg.endswith(", ".join(bundled_systems())) and "\n" not in msg
    assert load_system("acrobot").name == "acrobot"  # every listed name resolves
    for name in bundled_systems():
        assert load_system(name).path == URDF_DIR / f"{name}.urdf"


def test_missing_path_does_not_list_the_bundled_systems(tmp_path):
    with pytest.raises(URDFError, match=r"^URDF file not found: \S*nope\.urdf$"):
        load_system(tmp_path / "nope.urdf")


def test_directory_is_named_as_a_directory(tmp_path):
    for arg in (tmp_path, str(tmp_path)):
        with pytest.raises(URDFError, match=rf"^{tmp_path} is a directory, not a URDF file$"):
            load_system(arg)


# -- what the URDF says and the simulator ignores ------------------------------------------------
def test_panda_warns_about_limits_and_mimic_and_loads():
    p = example_robot_data_dir() / "panda_description" / "urdf" / "panda.urdf"
    with pytest.warns(UserWarning) as rec:
        s = System(p)
    msgs = [str(w.message) for w in rec]
    limits = next(m for m in msgs if "position limits" in m)
    assert "physmbrl does not enforce them" in limits
    for name in ("panda_joint1 [-2.8973, 2.8973]", "panda_joint4 [-3.0718, -0.0698]",
                 "panda_finger_joint1 [0, 0.04]", "panda_finger_joint2 [0, 0.04]"):
        assert name in limits, limits
    mimic = next(m for m in msgs if "<mimic>" in m)
    assert "panda_finger_joint2 (mimics panda_finger_joint1)" in mimic
    assert sum("position limits" in m for m in msgs) == 1 and sum("<mimic>" in m for m in msgs) == 1
    assert s.n == 9  # the mimic joint stays an independent degree of freedom


def test_narrow_revolute_limit_warns_naming_the_joint(tmp_path):
    p = edited(tmp_path, 'lower="-3.141592653589793" upper="3.141592653589793"', 'lower="-1" upper="1.5"')
    with pytest.warns(UserWarning, match=r"position limits in the URDF are ignored.*: link1_joint \[-1, 1\.5\]"):
        System(p)


def test_short_prismatic_rail_warns_naming_the_joint(tmp_path):
    p = _tree(tmp_path, [_link("cart", 1.0)],
              [_joint("slider", "world", "cart", "prismatic", axis="1 0 0").replace('lower="-100"', 'lower="-2"')])
    with pytest.warns(UserWarning, match=r"position limits.*: slider \[-2, 100\]"):
        System(p)


# -- gravity and dt ----------------------------------------------------------------------------
@pytest.mark.parametrize("attr, value", [("dt", "abc"), ("dt", "nan"), ("gravity", "abc"), ("gravity", "inf")])
def test_physmbrl_element_value_names_attribute_and_value(tmp_path, attr, value):
    old = 'dt="0.02"' if attr == "dt" else 'gravity="9.8"'
    with pytest.raises(PhysicsError) as err:
        System(edited(tmp_path, old, f'{attr}="{value}"'))
    assert f'<physmbrl {attr}="{value}">' in str(err.value) and repr(value) in str(err.value)


@pytest.mark.parametrize("gravity, message", [
    (math.nan, "gravity must be a finite number, got nan"),
    (math.inf, "gravity must be a finite number, got inf"),
    ([0.0, 0.0, -9.81], r"gravity must be a single number, got \[0.0, 0.0, -9.81\] \(shape \(3,\)\)"),
    ("down", "gravity must be a finite number, got 'down'"),
])
def test_non_finite_or_wrong_shape_gravity_is_refused(gravity, message):
    with pytest.raises(PhysicsError, match=message):
        System(URDF_DIR / "pendulum.urdf", gravity=gravity)


def test_gravity_and_dt_given_still_work():
    s = System(URDF_DIR / "pendulum.urdf", gravity=np.float64(3.0), dt="0.05")
    assert (s.gravity, s.dt) == (3.0, 0.05)


@pytest.mark.parametrize("dt", [math.nan, 0.0, -0.01, math.inf])
def test_simulator_refuses_a_bad_time_step(dt):
    s = System(URDF_DIR / "pendulum.urdf")
    with pytest.raises(PhysicsError, match="time step dt must be"):
        Simulator(s, dt=dt)
    with pytest.raises(PhysicsError, match="time step dt must be"):
        System(URDF_DIR / "pendulum.urdf", dt=dt)


# -- environments ------------------------------------------------------------------------------
def test_vector_env_step_before_reset_is_a_clear_error():
    venv = PhysmbrlVectorEnv("pendulum", 3, backend="pinocchio")
    with pytest.raises(RuntimeError, match=r"call reset\(\) before step\(\)"):
        venv.step(np.zeros((3, 1)))
    venv.reset(seed=0)
    obs, *_ = venv.step(np.zeros((3, 1)))
    assert obs.shape == (3, venv.task.obs_dim)


def test_single_env_step_and_state_before_reset_are_clear_errors():
    env = PhysmbrlEnv("pendulum")
    with pytest.raises(RuntimeError, match=r"call reset\(\) before step\(\)"):
        env.step(np.zeros(1))
    with pytest.raises(RuntimeError, match=r"call reset\(\)"):
        env.state
    env.reset(seed=0)
    env.step(np.zeros(1))
    assert env.state[0].shape == (1,)


def test_unphysical_inertia_can_be_downgraded_to_a_warning(tmp_path):
    """The escape hatch for published URDFs with unphysical links: the same tensor that is
    refused by default loads with a warning naming the link under unphysical_inertia='warn'."""
    from physmbrl.errors import PhysicsError
    from physmbrl.physics.system import System
    text = (Path(__file__).resolve().parents[2] / "urdf" / "pendulum.urdf").read_text()
    import re
    bad = re.sub(r'<inertia [^/]*/>', '<inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.5"/>', text, count=1)
    assert bad != text
    f = tmp_path / "bad.urdf"
    f.write_text(bad)
    with pytest.raises(PhysicsError, match="triangle inequality.*unphysical_inertia='warn'"):
        System(f)
    with pytest.warns(UserWarning, match="triangle inequality"):
        s = System(f, unphysical_inertia="warn")
    assert s.n == 1
    with pytest.raises(ValueError, match="unphysical_inertia"):
        System(f, unphysical_inertia="ignore")


# -- magnitudes no robot has, and what urdfdom prints -------------------------------------------
@pytest.mark.parametrize("old, new, match", [
    (MASS, '<mass value="1e308"/>', r"link 'link1': <inertial> <mass value=\"1e308\">: 1e\+308 kg is not a "
                                    r"robot link's mass \(physmbrl refuses more than 1e\+12 kg"),
    (MASS, '<mass value="2e12"/>', r"2e\+12 kg is not a robot link's mass"),
    (INERTIA, INERTIA.replace('ixx="0"', 'ixx="1e200"'), r"<inertia ixx=\"1e200\">: 1e\+200 kg m\^2 is not"),
    (INERTIAL_ORIGIN, INERTIAL_ORIGIN.replace("0 0 1.0", "0 0 1e300"),
     r"link 'link1': <inertial> <origin xyz=\"0 0 1e300\">: 1e\+300 m is not a robot's dimension"),
    (LIMIT, LIMIT.replace('effort="2.0"', 'effort="1e300"'),
     r"joint 'link1_joint': <limit effort=\"1e300\">: 1e\+300 is not a physical actuation scale"),
])
def test_extreme_values_are_refused_at_load_naming_link_or_joint(tmp_path, old, new, match):
    """1e308 kg loaded the pendulum and gave NaN energies (exit 0); an effort of 1e300 was found
    as a non-finite state at the first step; a huge length overflowed the mass matrix."""
    with pytest.raises(URDFError, match=match):
        System(edited(tmp_path, old, new))


def test_values_at_the_bounds_still_load(tmp_path):
    """The bounds refuse only what no robot has: 1e12 kg and an effort of 1e12 load."""
    s = load_quietly(edited(tmp_path, MASS, '<mass value="1e12"/>'))
    assert s.model.inertias[1].mass == 1e12
    s = load_quietly(edited(tmp_path, LIMIT, LIMIT.replace('effort="2.0"', 'effort="1e12"'), name="e.urdf"))
    assert s.scales[0] == 1e12


def test_urdfdom_errors_become_one_line_not_cpp_text_on_fd2(tmp_path, capfd):
    """urdfdom writes "Error: ... at line N in .../link.cpp" to file descriptor 2 and drops a
    <visual> it cannot parse: that text is now one warning (loaded) or part of the error."""
    text = PENDULUM.replace("<visual>\n      <origin xyz=\"0 0 0.5\"", "<visual>\n      <origin xyz=\"nan\"", 1)
    assert text != PENDULUM
    (tmp_path / "vis.urdf").write_text(text)
    capfd.readouterr()
    with pytest.warns(UserWarning, match=r"urdfdom could not parse part of the URDF and left it out: Unable to "
                                         r"parse component \[nan\].*Could not parse visual element for Link \[link1\]"):
        System(tmp_path / "vis.urdf")
    assert capfd.readouterr().err == ""
    (tmp_path / "tree.urdf").write_text(PENDULUM.replace('<child link="link1"/>', '<child link="nolink"/>'))
    with pytest.raises(URDFError, match=r"Pinocchio could not load .*tree.urdf: urdfdom: Failed to build tree: "
                                        r"child link \[nolink\] of joint \[link1_joint\] not found$"):
        System(tmp_path / "tree.urdf")
    assert capfd.readouterr().err == ""
