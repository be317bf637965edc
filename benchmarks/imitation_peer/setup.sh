#!/usr/bin/env bash
# Make (or refresh) the imitation peer's virtual environment and print its python.
#
#   PY=$(bash benchmarks/imitation_peer/setup.sh)
#   "$PY" benchmarks/imitation_peer/run_peer.py --help
#
# Idempotent: a stamp file in the venv records a finished install; the venv is rebuilt
# from scratch when requirements.txt is newer than the stamp (or the install never
# finished). pip's output goes to stderr, so stdout is only the python path.
# PYTHON picks the interpreter (default python3; it must be Python 3.11, as the pins are).
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
venv="$here/.venv"
req="$here/requirements.txt"
stamp="$venv/.preflab-peer-installed"
python="${PYTHON:-python3}"

if [[ -x "$venv/bin/python" && -f "$stamp" && ! "$req" -nt "$stamp" ]]; then
    echo "$venv/bin/python"
    exit 0
fi

version="$("$python" -c 'import sys; print("%d.%d" % sys.version_info[:2])')"
if [[ "$version" != "3.11" ]]; then
    echo "setup.sh: $python is Python $version; the pins in requirements.txt are for Python 3.11 (set PYTHON=...)" >&2
    exit 1
fi

echo "setup.sh: building $venv (a minute or two)" >&2
rm -rf "$venv"
"$python" -m venv "$venv"
# torch alone first, from its pinned line: the CPU build, never a CUDA one.
torch_pin="$(grep -E '^torch==' "$req" | sed 's/[[:space:]]*#.*//')"
"$venv/bin/pip" install --quiet --disable-pip-version-check "$torch_pin" >&2
"$venv/bin/pip" install --quiet --disable-pip-version-check -r "$req" >&2
"$venv/bin/python" -c "import imitation, stable_baselines3, gymnasium, mujoco, torch" >&2
touch "$stamp"
echo "$venv/bin/python"
