#!/usr/bin/env bash
# Installs PyTorch (CPU use; PyPI's Linux wheel brings its CUDA libraries, about 5.7 GB
# in all, installed in about 80 s here) into a git-ignored virtualenv for
# deploy/pytorch/bench_policy.py. Not needed by the tests or by CI.
set -euo pipefail
cd "$(dirname "$0")/../.."
venv=.cache/torch-venv
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
"$venv/bin/pip" install --quiet --upgrade pip
"$venv/bin/pip" install --quiet "torch==2.16.0" "numpy>=1.26" "safetensors>=0.4"
"$venv/bin/python" -c 'import torch; print("torch", torch.__version__)'
