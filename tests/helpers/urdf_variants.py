"""Bundled URDFs with changed joint dynamics, written to a test's tmp_path."""

from __future__ import annotations

import re

from physmbrl.physics.system import URDF_DIR


def with_dynamics(tmp_path, base: str, damping, friction, name: str | None = None, positive_inertia=False):
    """urdf/<base>.urdf with <dynamics damping friction> on its joints (root to tip)."""
    text = (URDF_DIR / f"{base}.urdf").read_text()
    it = iter(zip(damping, friction))

    def add(m):
        d, f = next(it)
        return f'{m.group(0)}\n    <dynamics damping="{d!r}" friction="{f!r}"/>'

    text = re.sub(r"<limit [^>]*/>", add, text)
    if positive_inertia:  # MuJoCo refuses zero principal moments; about the y axes they do not matter
        text = re.sub(r'(i[xyz]{2})="0"', r'\1="1e-06"', text)
        text = re.sub(r'(i(xy|xz|yz))="1e-06"', r'\1="0"', text)
    path = tmp_path / f"{name or base}.urdf"
    path.write_text(text)
    return path
