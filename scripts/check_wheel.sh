#!/usr/bin/env bash
# The release check CI runs after the tests: build the wheel (and the sdist) from a clean copy
# of this checkout, install the wheel non-editable into a scratch venv and run it outside the
# repository.  An editable install hides missing package data (it reads the files from the
# checkout); this is what a user who installs the wheel sees.
#
#   bash scripts/check_wheel.sh [PYTHON]     (default: .venv/bin/python, else python3)
#
# PYTHON's environment provides pip and the dependencies (torch, pinocchio, ...): the scratch
# venv has only the wheel in its own site-packages and reaches PYTHON's site-packages after it,
# without PYTHON's editable physmbrl (its .pth is left out), so `import physmbrl` must load the
# wheel.  Needs no network beyond pip's usual index for the build requirement (setuptools).
# Fails on: any setuptools warning in the build; a run-time file missing from the wheel or the
# sdist (or there twice); `physmbrl simulate acrobot` / `python -m physmbrl` failing in /tmp;
# the gymnasium ids not registered by `import physmbrl.env`.
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/.." && pwd)
PY=${1:-}
if [ -z "$PY" ]; then
  if [ -x "$ROOT/.venv/bin/python" ]; then PY=$ROOT/.venv/bin/python; else PY=python3; fi
fi
# The caller's PYTHONPATH (a worktree's, in a test run) would load physmbrl from there instead.
unset PYTHONPATH PYTHONHOME
TMP=$(mktemp -d "${TMPDIR:-/tmp}/physmbrl-wheel.XXXXXX")
trap 'rm -rf "$TMP"' EXIT
say() { echo "check_wheel: $*" >&2; }
fail() { echo "check_wheel: FAILED: $*" >&2; exit 1; }

# 1. A clean copy (tracked and untracked-but-not-ignored files; symlinks kept as symlinks), so
#    that a stale build/ or *.egg-info in the checkout cannot add files the sources lack.
mkdir "$TMP/src"
(cd "$ROOT" && git ls-files -z --cached --others --exclude-standard | tar --null -T - -cf -) \
  | tar -xf - -C "$TMP/src"

# 2. The wheel, with setuptools' messages (-v) kept to look for warnings.
say "building the wheel"
(unset PYTHONDONTWRITEBYTECODE  # else distutils warns that byte-compiling is disabled
 "$PY" -m pip wheel --no-deps -v -w "$TMP/dist" "$TMP/src" >"$TMP/build.log" 2>&1) \
  || { tail -40 "$TMP/build.log" >&2; fail "pip wheel failed (log above)"; }
if grep -nE "Warning|warning:|^ *!!$" "$TMP/build.log" >"$TMP/warnings"; then
  cat "$TMP/warnings" >&2; fail "the wheel build printed warnings (above)"
fi
WHEEL=$(ls "$TMP"/dist/physmbrl-*.whl)

# 3. The sdist, by setuptools' own backend (the one in PYTHON's environment, >= 77 as the build
#    requires), from the copy: the repository-root symlink urdf -> physmbrl/urdf must not
#    break it or put the URDFs in twice.
(cd "$TMP/src" && unset PYTHONDONTWRITEBYTECODE \
  && "$PY" -W error -c "from setuptools import build_meta as b; b.build_sdist('$TMP/sdist')" \
  >"$TMP/sdist.log" 2>&1) || { tail -40 "$TMP/sdist.log" >&2; fail "the sdist build failed (log above)"; }
SDIST=$(ls "$TMP"/sdist/physmbrl-*.tar.gz)

# 4. Contents: every file the package reads at run time, once, in both.
"$PY" - "$WHEEL" "$SDIST" "$ROOT" <<'EOF' || fail "the wheel or the sdist lacks files (above)"
import collections, pathlib, sys, tarfile, zipfile
wheel, sdist, root = sys.argv[1], sys.argv[2], pathlib.Path(sys.argv[3])
needed = sorted(str(p.relative_to(root)) for pattern in
                ("physmbrl/urdf/*.urdf", "physmbrl/backends/native/*.cpp", "physmbrl/backends/native/csrc/*/*.h",
                 "physmbrl/pretrained/*.pt")
                for p in root.glob(pattern)) + ["physmbrl/py.typed"]
assert len([n for n in needed if n.endswith(".urdf")]) >= 7, needed
w = collections.Counter(zipfile.ZipFile(wheel).namelist())
with tarfile.open(sdist) as t:
    s = collections.Counter("/".join(n.split("/")[1:]) for n in t.getnames())
bad = [f"wheel: {n} x{w[n]}" for n in needed if w[n] != 1]
bad += [f"sdist: {n} x{s[n]}" for n in needed + ["LICENSE"] if s[n] != 1]
bad += [f"wheel: stray top-level {n}" for n in w if not n.startswith(("physmbrl/", "physmbrl-"))]
if not any(n.endswith(".dist-info/licenses/LICENSE") for n in w):
    bad.append("wheel: no LICENSE in the dist-info")
for b in bad:
    print("check_wheel:", b, file=sys.stderr)
sys.exit(1 if bad else 0)
EOF

# 5. A scratch venv with the wheel alone in its site-packages, then PYTHON's site-packages and
#    its .pth files except the editable physmbrl's ("000-" sorts the path before the others).
say "installing $(basename "$WHEEL") into a scratch venv"
"$PY" -m venv --without-pip "$TMP/venv"
SITE=$("$TMP/venv/bin/python" -c "import sysconfig; print(sysconfig.get_path('purelib'))")
PARENT=$("$PY" -c "import sysconfig; print(sysconfig.get_path('purelib'))")
echo "$PARENT" >"$SITE/000-physmbrl-check-parent.pth"
for pth in "$PARENT"/*.pth; do
  case "$(basename "$pth")" in *physmbrl*) ;; *) cp "$pth" "$SITE/" ;; esac
done
"$PY" -m pip --python "$TMP/venv/bin/python" install -q --no-deps --no-build-isolation "$WHEEL" \
  || fail "pip install of the wheel failed"

# 6. Run it from outside the repository.
mkdir "$TMP/run" && cd "$TMP/run"
VPY=$TMP/venv/bin/python
where=$("$VPY" -c "import physmbrl; print(physmbrl.__file__)")
case "$where" in "$SITE"/*) ;; *) fail "import physmbrl loads $where, not the wheel in $SITE" ;; esac
say "physmbrl is $where"
"$TMP/venv/bin/physmbrl" simulate acrobot --steps 50 >"$TMP/cli.out" 2>&1 \
  || { cat "$TMP/cli.out" >&2; fail "'physmbrl simulate acrobot' failed in $PWD"; }
"$VPY" -m physmbrl simulate acrobot --steps 50 >"$TMP/main.out" 2>&1 \
  || { cat "$TMP/main.out" >&2; fail "'python -m physmbrl simulate acrobot' failed in $PWD"; }
"$TMP/venv/bin/physmbrl" pretrained >"$TMP/pre.out" 2>&1 \
  || { cat "$TMP/pre.out" >&2; fail "'physmbrl pretrained' failed in $PWD"; }
for f in "$ROOT"/physmbrl/pretrained/*.pt; do
  [ -e "$f" ] || continue
  grep -q "^$(basename "$f" .pt) " "$TMP/pre.out" || { cat "$TMP/pre.out" >&2; fail "the installed wheel does not list $(basename "$f")"; }
done
"$VPY" - <<'EOF' || fail "the gymnasium environments of the installed wheel (above)"
import sys
import gymnasium as gym
import physmbrl.env
from physmbrl.physics.system import bundled_systems
ids = physmbrl.env.gym_ids()
assert set(ids.values()) == set(bundled_systems()), (ids, bundled_systems())
for env_id in ids:
    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype.name == "uint8" and frame.ndim == 3 and frame.shape[2] == 3, (env_id, frame.shape)
    env.close()
print(f"check_wheel: {len(ids)} gymnasium ids make and render", file=sys.stderr)
EOF
"$VPY" -c "import gymnasium as gym; gym.make('physmbrl.env:physmbrl/Acrobot-v0').reset(seed=0)" \
  || fail "gymnasium.make('physmbrl.env:physmbrl/Acrobot-v0') failed with the wheel installed"
say "OK ($(basename "$WHEEL"): package data present, CLI and python -m physmbrl run in $PWD)"
