#!/usr/bin/env bash
# Installs llama-cpp-python[server] 0.3.36 — the real OpenAI-compatible server the
# planner's tests start — into a venv outside the repo (default ~/.cache/sagenav).
# Built from source once (about 15 minutes on 2 cores) with the flags that make it
# generate on this machine (FACTS.md: the native build segfaults); the built wheels are
# kept, so later runs install in seconds.
set -euo pipefail

home="${SAGENAV_LLAMA_HOME:-$HOME/.cache/sagenav}"
venv="$home/llama-venv"
wheels="$home/wheels"
spec="llama-cpp-python[server]==0.3.36"

if "$venv/bin/python" -c "import llama_cpp.server" >/dev/null 2>&1; then
  exit 0
fi
mkdir -p "$wheels"
if ! ls "$wheels"/llama_cpp_python-0.3.36-*.whl >/dev/null 2>&1; then
  echo "building $spec from source (about 15 minutes, once)" >&2
  CMAKE_ARGS="-DGGML_NATIVE=OFF -DGGML_AVX512=OFF -DGGML_AMX_INT8=OFF" \
    python3 -m pip wheel --quiet --wheel-dir "$wheels" "$spec"
fi
python3 -m venv "$venv"
"$venv/bin/pip" install --quiet --no-index --find-links "$wheels" "$spec"
"$venv/bin/python" -c "import llama_cpp.server" && echo "llama-cpp-python server ready in $venv" >&2
