"""A randomly generated branching robot, to test the dynamics beyond planar chains.

Joints of every supported kind (revolute about x, y, z and an unaligned axis, continuous,
prismatic along an aligned and an unaligned axis), origins with random rotations and
offsets, a link with two children (a tree, not a chain), a fixed joint (merged by
Pinocchio into its parent body), and full random inertias with off-diagonal terms and
centre-of-mass offsets.  Some joints are actuated (effort > 0), some passive.
"""

import numpy as np

JOINTS = [  # name, parent link, child link, type, axis, effort
    ("j1", "base", "l1", "prismatic", (1, 0, 0), 5.0),
    ("j2", "l1", "l2", "revolute", (0, 1, 0), 0.0),
    ("j3", "l2", "l3", "revolute", (1, 0, 0), 2.0),
    ("j4", "l2", "l4", "continuous", (0, 0, 1), 0.0),  # second child of l2: a branch
    ("j5", "l4", "l5", "revolute", (0.6, 0.0, 0.8), 1.0),
    ("j6", "l3", "l6", "prismatic", (0.0, 0.6, 0.8), 0.0),
]


def _inertia(rng, m):
    """A full, physically consistent inertia tensor: a solid box of mass m with random sides,
    rotated at random (so its principal moments obey the triangle inequality)."""
    R, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    a, b, c = rng.uniform(0.1, 0.8, 3)
    moments = m / 12.0 * np.array([b * b + c * c, a * a + c * c, a * a + b * b])
    return R @ np.diag(moments) @ R.T


def tree_urdf(seed: int = 0) -> str:
    rng = np.random.default_rng(seed)
    links = ["base"] + [j[2] for j in JOINTS] + ["tip"]
    out = ['<?xml version="1.0"?>', '<robot name="random_tree">', '  <physmbrl dt="0.01" gravity="9.81"/>']
    for name in links:
        if name == "base":
            out.append('  <link name="base"/>')
            continue
        m = rng.uniform(0.2, 1.5)
        c = rng.uniform(-0.3, 0.3, 3)
        I = _inertia(rng, m)
        out.append(f'  <link name="{name}"><inertial><origin xyz="{c[0]} {c[1]} {c[2]}" rpy="0 0 0"/>'
                   f'<mass value="{m}"/><inertia ixx="{I[0, 0]}" ixy="{I[0, 1]}" ixz="{I[0, 2]}" '
                   f'iyy="{I[1, 1]}" iyz="{I[1, 2]}" izz="{I[2, 2]}"/></inertial></link>')
    for name, parent, child, kind, axis, effort in JOINTS:
        xyz = rng.uniform(-0.5, 0.5, 3)
        rpy = rng.uniform(-np.pi, np.pi, 3)
        limit = ('<limit lower="-100" upper="100" effort="%s" velocity="100"/>' % effort
                 if kind != "continuous" else '<limit effort="%s" velocity="100"/>' % effort)
        out.append(f'  <joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
                   f'<origin xyz="{xyz[0]} {xyz[1]} {xyz[2]}" rpy="{rpy[0]} {rpy[1]} {rpy[2]}"/>'
                   f'<axis xyz="{axis[0]} {axis[1]} {axis[2]}"/>{limit}</joint>')
    out.append('  <joint name="tip_fixed" type="fixed"><parent link="l5"/><child link="tip"/>'
               '<origin xyz="0.1 0.2 0.3" rpy="0.3 -0.2 0.1"/></joint>')
    out.append("</robot>")
    return "\n".join(out)


def write_tree_urdf(path, seed: int = 0):
    path.write_text(tree_urdf(seed))
    return path


EXTRA_SYSTEMS = ["erd_double_pendulum", "erd_double_pendulum_continuous", "random_tree"]


def load_test_system(name: str):
    """A paper system by name, example-robot-data's double pendulum ('erd_<urdf stem>'), or
    'random_tree' (every supported joint kind, rotated origins, a branch)."""
    import tempfile
    import warnings
    from pathlib import Path

    from physmbrl import paper
    from physmbrl.physics.system import URDF_DIR, System, example_robot_data_dir

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # erd's URDF has position limits, which physmbrl ignores
        if name in paper.SYSTEMS:
            return System(URDF_DIR / f"{name}.urdf")
        if name == "random_tree":
            return System(write_tree_urdf(Path(tempfile.mkdtemp()) / "tree.urdf"))
        stem = name.removeprefix("erd_")
        return System(example_robot_data_dir() / "double_pendulum_description" / "urdf" / f"{stem}.urdf")
