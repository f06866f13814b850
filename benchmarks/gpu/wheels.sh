#!/usr/bin/env bash
# Downloads the wheels of benchmarks/gpu/wheels.txt for the GPU machine (Python 3.12, x86-64)
# into ./.whl, which `run.sh` installs there (the machine is offline). Name .whl in `carry`.
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
mkdir -p .whl
grep -v '^\s*#' benchmarks/gpu/wheels.txt | grep -v '^\s*$' | xargs python3 -m pip download -q --no-deps \
  --only-binary=:all: --python-version 3.12 --implementation cp --platform manylinux_2_28_x86_64 \
  --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
  --platform manylinux_2_34_x86_64 -d .whl
du -sh .whl
