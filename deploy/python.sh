#!/usr/bin/env bash
# The Python client (client/python): a virtual environment with the exact
# versions of client/python/requirements.txt (from PyPI), and the package
# installed into it with `pip install ./client/python`, which builds its
# extension over the repository's model code and generates metaadapt.v1
# from proto/. Idempotent: the environment and the extension's build tree
# (build/python) are kept, so a second run rebuilds only what changed.
#
#   deploy/python.sh            # build/venv, then: build/venv/bin/python -c 'import metaadapt'
#   METAADAPT_VENV=DIR deploy/python.sh
set -euo pipefail
cd "$(dirname "$0")/.."
venv="${METAADAPT_VENV:-$PWD/build/venv}"
python="${METAADAPT_PYTHON:-python3}"
if [ ! -x "$venv/bin/python" ]; then
  echo "python: creating $venv with $("$python" --version)"
  "$python" -m venv "$venv"
fi
export CMAKE_BUILD_PARALLEL_LEVEL="${METAADAPT_JOBS:-2}"
pip=("$venv/bin/python" -m pip --disable-pip-version-check -q)
"${pip[@]}" install -r client/python/requirements.txt
# --no-build-isolation: build with the pinned scikit-build-core, pybind11 and
# grpcio-tools just installed, not whatever PyPI has today.
"${pip[@]}" install --no-build-isolation --no-deps --force-reinstall ./client/python
"$venv/bin/python" -c 'import metaadapt, metaadapt._native; print("python: metaadapt", metaadapt.__version__, "in", "'"$venv"'")'
