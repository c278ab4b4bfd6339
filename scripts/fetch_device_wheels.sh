#!/usr/bin/env bash
# Fill the ignored .whl/ with the Python 3.12 wheels the device image lacks (it has jax+CUDA, flax,
# optax, numpy, scipy, absl, etils): mujoco and mujoco-mjx at the versions installed here, so the GPU
# runs the same physics code as the tests, plus what those two import, and flatbuffers (jax.export's
# files, tensegrax/jaxcache.py): ~18 MB; carry ".whl" in `run` (a call carries at most 64 MiB with the
# working tree, whose tracked files are ~36 MB).
#   bash scripts/fetch_device_wheels.sh      (after `pip install -e .`)
# GL=1 adds MuJoCo's viewer wheels and PyOpenGL (~13 MB more) and the EGL loaders (below), for posture renders
# rather than wireframes; check the carry still fits.
set -euo pipefail
cd "$(dirname "$0")/.."
v() { python -c "from importlib.metadata import version; print(version('$1'))"; }
MJ=$(v mujoco) MJX=$(v mujoco-mjx)
pkgs=("mujoco==$MJ" "mujoco-mjx==$MJX" trimesh flatbuffers) viewer=(websockets glfw pyopengl)
# mujoco 4.1 split its compiled core and viewer into packages of their own
python - <<PY && pkgs+=("mujoco-core==$MJ") && viewer+=("mujoco-studio==$MJ" "mujoco-studio-wasm==$MJ")
import sys
from importlib.metadata import PackageNotFoundError, version
try:
    version("mujoco-core")
except PackageNotFoundError:
    sys.exit(1)
PY
if [ "${GL:-0}" = 1 ]; then pkgs+=("${viewer[@]}"); fi
rm -rf .whl && mkdir .whl
python -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
  --platform manylinux_2_28_x86_64 --platform manylinux2014_x86_64 --platform any -d .whl "${pkgs[@]}"
ls .whl && du -sh .whl
# GL=1: also the GL loaders MuJoCo's EGL renderer needs on the device (the image has none), as Debian packages
# in the ignored .gl/; scripts/device_bench.sh unpacks them (carry ".gl" too) and checks a render before it
# sets MUJOCO_GL=egl, so posture figures are renders rather than wireframes.
if [ "${GL:-0}" = 1 ]; then
  grep -qx '/.gl/' .git/info/exclude 2>/dev/null || grep -qx '/.gl/' .gitignore || echo '/.gl/' >> .git/info/exclude
  rm -rf .gl && mkdir -p .gl /tmp/amd64-lists/partial
  o='-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=/tmp/amd64-lists'
  apt-get $o update -qq && (cd .gl && apt-get $o download -qq libvulkan1 libegl1 libglvnd0 libopengl0 libgl1 libglx0 libgles2)
  ls .gl && du -sh .gl
fi
