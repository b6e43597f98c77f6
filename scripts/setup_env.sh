#!/usr/bin/env bash
# Create .venv with Python 3.12 and install lerobot_lift with its test extra (about 3 minutes, 5 GB:
# PyPI's torch is the CUDA build; it runs on the CPU too).
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x .venv/bin/python ]; then
  py=""
  for cand in "python3.12" "$HOME/.pyenv/versions/3.12.1/bin/python3.12"; do
    if PYENV_VERSION=3.12.1 "$cand" -c 'import sys; assert sys.version_info[:2] == (3, 12)' 2>/dev/null; then
      py="$cand"; break
    fi
  done
  if [ -z "$py" ] && command -v pyenv >/dev/null; then
    py="$(pyenv root)/versions/$(pyenv versions --bare | grep '^3\.12' | tail -1)/bin/python3.12"
  fi
  [ -n "$py" ] || { echo "setup_env.sh: no Python 3.12 found (lerobot 0.7 needs >= 3.12)" >&2; exit 1; }
  PYENV_VERSION=3.12.1 "$py" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
# setuptools warns on every editable install that a same-named folder may shadow the package (here it is
# the package): quiet, so the set-up prints only what needs reading.
PYTHONWARNINGS="ignore:Editable installation" .venv/bin/python -m pip install -q -e '.[test]'
.venv/bin/python -c "import lerobot_lift, lerobot; print('lerobot_lift ready on lerobot', lerobot.__version__)"
