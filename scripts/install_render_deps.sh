#!/usr/bin/env bash
# Install the system libraries torchmsk's offscreen renderer needs (Debian / Ubuntu).
#
#   libegl1      EGL, through which pyrender renders without a display (PYOPENGL_PLATFORM=egl)
#   libgl1       the OpenGL dispatch library PyOpenGL loads
#   libopengl0   the OpenGL (GLVND) library PyOpenGL's EGL platform loads
#   libxrender1  needed by pyglet, which pyrender imports for its viewer
#
# On a machine without a GPU these pull in Mesa, whose software rasteriser llvmpipe then renders;
# with an NVIDIA GPU, its driver's EGL is used instead. Idempotent: packages already installed are
# left alone (nothing is downloaded). Runs as root, or through sudo when not root.
# The Python side is the render extra: pip install 'torchmsk[render]'.
set -euo pipefail

PACKAGES=(libegl1 libgl1 libopengl0 libxrender1)

missing=()
for pkg in "${PACKAGES[@]}"; do
    if ! dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed"; then
        missing+=("$pkg")
    fi
done

if [ ${#missing[@]} -eq 0 ]; then
    echo "install_render_deps: already installed: ${PACKAGES[*]}"
    exit 0
fi

if ! command -v apt-get >/dev/null 2>&1; then
    echo "install_render_deps: apt-get not found; install these by hand: ${missing[*]}" >&2
    exit 1
fi

if [ "$(id -u)" -eq 0 ]; then
    SUDO=()
elif command -v sudo >/dev/null 2>&1; then
    SUDO=(sudo)
else
    echo "install_render_deps: not root and no sudo; as root run: apt-get install -y ${missing[*]}" >&2
    exit 1
fi

echo "install_render_deps: installing ${missing[*]}"
export DEBIAN_FRONTEND=noninteractive
"${SUDO[@]}" apt-get update -qq
"${SUDO[@]}" apt-get install -y -qq --no-install-recommends "${missing[@]}"
echo "install_render_deps: done"
