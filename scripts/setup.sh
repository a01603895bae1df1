#!/usr/bin/env bash
# Idempotent set-up: a virtual environment in .venv with physmbrl installed (editable).
# An editable install reads the checkout's files; what a wheel carries (the bundled URDFs in
# physmbrl/urdf/ included) is checked by scripts/check_wheel.sh, which .ci/run runs after the tests.
# torch is installed first, pinned to the CPU wheel this kind of machine keeps on disk,
# so that the project's "torch>=2.2" range does not pull a multi-GB CUDA build.
# Elsewhere set PHYSMBRL_TORCH to the requirement you want (e.g. "torch" or "torch==2.5.1").
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${PHYSMBRL_VENV:-.venv}
TORCH_REQ=${PHYSMBRL_TORCH:-torch==2.13.0}
# Headless Chromium for the browser check of `physmbrl replay --html` (tests/viz/test_replay.py).
# Checked on every run, before the stamp below: it is cheap, and set-up never fails on it
# (without it the test is skipped with the reason).  PHYSMBRL_NO_CHROMIUM=1 skips this step.
if [ -z "${PHYSMBRL_NO_CHROMIUM:-}" ] && [ ! -x /usr/bin/chromium ] && [ "$(id -u)" = 0 ] \
   && command -v apt-get >/dev/null 2>&1; then
  echo "physmbrl set-up: installing Debian's chromium (for the headless browser test)" >&2
  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium) >&2 \
    || echo "physmbrl set-up: could not install chromium; the browser test will be skipped" >&2
fi
stamp="$VENV/.physmbrl-setup"
want=$(cat pyproject.toml scripts/setup.sh | sha256sum | cut -d' ' -f1)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then exit 0; fi
echo "physmbrl set-up: creating $VENV (once; a few minutes)" >&2
[ -x "$VENV/bin/python" ] || python3 -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --upgrade pip >&2
if ! "$VENV/bin/python" -c "import torch" 2>/dev/null; then
  "$VENV/bin/python" -m pip install -q "$TORCH_REQ" >&2
fi
"$VENV/bin/python" -m pip install -q -e ".[test]" >&2
echo "$want" > "$stamp"
