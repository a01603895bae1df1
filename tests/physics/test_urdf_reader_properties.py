"""Property-based tests of the URDF reader: a bundled URDF truncated, with characters flipped,
or with a numeric attribute replaced by junk, huge, tiny or non-finite values, either loads and
simulates with finite results, or is refused with one :class:`PhysmbrlError` line and exit
code 2 -- never a traceback, a numpy warning, C++ text on stderr, or NaN in the summary."""

import re
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from physmbrl.cli import main
from physmbrl.physics.trajectory import simulate
from physmbrl.errors import PhysmbrlError
from physmbrl.physics.system import URDF_DIR, System

BUNDLED = sorted(URDF_DIR.glob("*.urdf"))
TEXTS = {p.name: p.read_text() for p in BUNDLED}
NUMERIC_ATTR = re.compile(r'(\w+)="([-+0-9.eE ]+)"')  # value, xyz, rpy, ixx, effort, lower, dt, ...
ODD_NUMBERS = ["nan", "inf", "-inf", "1e308", "-1e308", "1e300", "1e13", "1e400", "1e-300", "-1",
               "0", "", " ", "1e", "0x10", "1,5", "1 2", "1 2 3 4", "NaN NaN NaN", "1e300 0 0"]

urdf_name = st.sampled_from(sorted(TEXTS))


@st.composite
def garbled_urdf(draw) -> str:
    """One of: a truncated file, random characters flipped, a numeric attribute replaced."""
    text = TEXTS[draw(urdf_name)]
    how = draw(st.sampled_from(["truncate", "flip", "attribute", "attribute"]))
    if how == "truncate":
        return text[:draw(st.integers(0, len(text) - 1))]
    if how == "flip":
        chars = list(text)
        for _ in range(draw(st.integers(1, 8))):
            i = draw(st.integers(0, len(chars) - 1))
            chars[i] = draw(st.sampled_from(list('<>/"= \n0123456789.-eEx') + ["\x00", "é"]))
        return "".join(chars)
    matches = list(NUMERIC_ATTR.finditer(text))
    m = draw(st.sampled_from(matches))
    value = draw(st.one_of(st.sampled_from(ODD_NUMBERS), st.text(max_size=12),
                           st.floats(allow_nan=True, allow_infinity=True).map(repr)))
    value = value.replace('"', "&quot;").replace("<", "&lt;").replace("&", "&amp;")
    return text[:m.start(2)] + value + text[m.end(2):]


def _write(tmp: str, text: str) -> Path:
    p = Path(tmp) / "garbled.urdf"
    p.write_bytes(text.encode("utf-8", "surrogatepass"))
    return p


@settings(max_examples=60, deadline=None)
@given(text=garbled_urdf())
def test_garbled_urdf_loads_and_simulates_finitely_or_raises_physmbrl_error(text):
    """The library: System + 5 steps give finite arrays, or a PhysmbrlError (nothing else)."""
    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            s = System(_write(tmp, text))
            traj = simulate(s, 5)
        except PhysmbrlError as err:
            assert "\n" not in str(err), str(err)
            traj = None
    assert not [w for w in caught if issubclass(w.category, RuntimeWarning)], [str(w.message) for w in caught]
    if traj is not None:
        for key in ("q", "v", "energy", "work", "dissipated", "reward"):
            assert np.isfinite(traj[key]).all(), key


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(text=garbled_urdf())
def test_garbled_urdf_on_the_cli_is_success_or_one_error_line(text, capfd):
    """The command line, in-process: exit 0 with a summary without nan/inf, or exit 2 and one
    'physmbrl simulate: error:' line (capfd: C++ text written to fd 2 would show, too)."""
    capfd.readouterr()
    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rc = main(["simulate", str(_write(tmp, text)), "--steps", "5"])
    out, err = capfd.readouterr()
    assert not [w for w in caught if issubclass(w.category, RuntimeWarning)]
    lines = [x for x in err.splitlines() if x.strip() and not x.startswith("physmbrl: warning:")]
    if rc == 0:
        assert lines == [], err
        assert not re.search(r"\b(nan|inf)\b", out, re.IGNORECASE), out
    else:
        assert rc == 2 and len(lines) == 1 and lines[0].startswith("physmbrl simulate: error: "), err
        assert "Traceback" not in err


@pytest.mark.parametrize("value", ["1e308", "1e13", "nan", "1e400"])
def test_extreme_mass_of_each_bundled_urdf_is_refused_naming_the_link(tmp_path, value):
    """Every bundled URDF, each link's mass replaced: refused at load naming that link (1e308
    used to load the pendulum and report NaN energies; on the chains it blamed an 'inertia about
    the joint's axis')."""
    for p in BUNDLED:
        text = p.read_text()
        for m in re.finditer(r'<link name="([^"]+)">\s*<inertial>.*?<mass value="([^"]+)"/>', text, re.S):
            bad = tmp_path / p.name
            bad.write_text(text[:m.start(2)] + value + text[m.end(2):])
            with pytest.raises(PhysmbrlError, match=rf"link '{m.group(1)}': <inertial> <mass value=\"{value}\">"):
                System(bad)
