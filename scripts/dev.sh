#!/usr/bin/env bash
# One entry point for the README's two Quick-start commands.
#   bash scripts/dev.sh demo   set up (if needed) and render/run the built-in scenes
#   bash scripts/dev.sh test   set up (if needed) and run the whole test suite
#   bash scripts/dev.sh torchocc ARGS   any torchocc command (the console script lives in .venv/bin)
#   bash scripts/dev.sh blender         Blender 5 (bpy) in .venv-blender, for scripts/blender_frames.py
# Set-up: Debian EGL/Mesa packages (pyrender headless), a virtual environment in .venv,
# and the package with torch pinned to 2.13.0 so pip never downloads a CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
VENV=${TORCHOCC_VENV:-$ROOT/.venv}
TORCH_PIN=${TORCHOCC_TORCH:-torch==2.13.0}
export PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}
if [ -f /usr/lib/x86_64-linux-gnu/libLLVM-19.so ]; then
  export DRJIT_LIBLLVM_PATH=${DRJIT_LIBLLVM_PATH:-/usr/lib/x86_64-linux-gnu/libLLVM-19.so}
fi

need_apt() {
  local missing=()
  command -v dpkg-query >/dev/null 2>&1 || return 0   # not a Debian system: nothing to check
  for p in libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 libgl1; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
  done
  # Debian's own python3 needs python3-venv for 'python3 -m venv'
  python3 -c "import ensurepip" >/dev/null 2>&1 || missing+=(python3-venv)

  if [ ${#missing[@]} -gt 0 ]; then
    echo "[setup] installing Debian packages: ${missing[*]}"
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO=sudo
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
  fi
  # Optional: Mitsuba's llvm variant (the cross-check of the ray tracer) needs LLVM >= 16.
  if ! dpkg-query -W -f='${Status}' libllvm19 2>/dev/null | grep -q "install ok installed"; then
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO=sudo
    [ ${#missing[@]} -gt 0 ] || $SUDO apt-get update -qq || true
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends libllvm19 \
      || echo "[setup] libllvm19 not available: the Mitsuba cross-check will use scalar_rgb or skip"
  fi
}

setup() {
  need_apt
  local stamp="$VENV/.torchocc-setup"
  local want; want=$(cat pyproject.toml scripts/dev.sh | sha256sum | cut -c1-16)
  if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
    return 0
  fi
  # pip's own progress on a terminal; quiet in logs (CI)
  local quiet=""; [ -t 1 ] || quiet="-q"
  if [ -x "$VENV/bin/python" ]; then
    echo "[setup] updating the virtual environment in $VENV (pyproject.toml or this script changed)"
  else
    echo "[setup] creating the virtual environment in $VENV"
    python3 -m venv "$VENV"
  fi
  echo "[setup] upgrading pip"
  "$VENV/bin/pip" install $quiet -U pip
  # torch first and pinned: a bare 'torch' requirement would pull a multi-GB CUDA build.
  echo "[setup] installing $TORCH_PIN (CPU build unless TORCHOCC_TORCH says otherwise)"
  "$VENV/bin/pip" install $quiet "$TORCH_PIN"
  echo "[setup] installing torchocc with the kernel, exr, render, reference, mitsuba and dev extras"
  "$VENV/bin/pip" install $quiet -e ".[kernel,exr,render,reference,mitsuba,dev]" "$TORCH_PIN"
  echo "$want" > "$stamp"
  echo "[setup] done"
}

cmd=${1:-}
shift || true
case "$cmd" in
  setup) setup ;;
  demo)
    setup
    "$VENV/bin/torchocc" demo --out "${1:-out/demo}"
    ;;
  test)
    setup
    "$VENV/bin/python" -m pytest -q "$@"
    ;;
  torchocc)  # any torchocc command, e.g. bash scripts/dev.sh torchocc inspect out/demo/gbuffers/box/frame_0000.exr
    setup
    "$VENV/bin/torchocc" "$@"
    ;;
  blender)  # Blender 5 as a Python module (about 1 GB) in a venv of its own, for scripts/blender_frames.py
    BVENV=${TORCHOCC_BLENDER_VENV:-$ROOT/.venv-blender}
    [ -x "$BVENV/bin/python" ] || python3 -m venv "$BVENV"
    echo "[setup] installing bpy==5.0.1 into $BVENV"
    "$BVENV/bin/pip" install -q "bpy==5.0.1"
    ;;
  *) echo "usage: bash scripts/dev.sh {setup|demo|test|torchocc|blender} [args]" >&2; exit 2 ;;
esac
