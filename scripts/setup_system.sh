#!/bin/sh
# System libraries the Python wheels need on Linux: Open3D's ray casting (libusb-1.0, libgomp, EGL/GL) and VTK's
# off-screen previews (EGL/GL). A no-op when they are already there or on a system that does not need
# them (macOS, Windows); installs them with apt-get on Debian/Ubuntu (as root, or through sudo); prints
# what to install and fails otherwise. The README's quick start and .ci/run both call it.
set -eu

PACKAGES="libusb-1.0-0 libgomp1 libegl1 libgl1 libglx-mesa0 libgl1-mesa-dri libxrender1"
# one shared object per package that the wheels load (the mesa DRI drivers have no soname to probe)
LIBRARIES="libusb-1.0.so.0 libgomp.so.1 libEGL.so.1 libGL.so.1 libGLX_mesa.so.0 libXrender.so.1"

[ "$(uname -s)" = "Linux" ] || exit 0

have_library() {
  if command -v ldconfig >/dev/null 2>&1 || [ -x /sbin/ldconfig ]; then
    PATH="$PATH:/sbin:/usr/sbin" ldconfig -p 2>/dev/null | grep -q " $1 " && return 0
  fi
  for dir in /lib /usr/lib /lib64 /usr/lib64 /lib/*-linux-gnu /usr/lib/*-linux-gnu; do
    [ -e "$dir/$1" ] && return 0
  done
  return 1
}

missing=""
for lib in $LIBRARIES; do
  have_library "$lib" || missing="$missing $lib"
done
[ -z "$missing" ] && exit 0

echo "setup_system: missing system libraries:$missing" >&2
if command -v apt-get >/dev/null 2>&1; then
  if [ "$(id -u)" -eq 0 ]; then
    SUDO=""
  elif command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then
    SUDO="sudo -n"
  else
    echo "setup_system: cannot install them without root; run as root:" >&2
    echo "  apt-get update && apt-get install -y --no-install-recommends $PACKAGES" >&2
    exit 1
  fi
  echo "setup_system: installing $PACKAGES with apt-get" >&2
  if $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq \
      --no-install-recommends $PACKAGES >/dev/null; then
    exit 0
  fi
  echo "setup_system: apt-get could not install them (offline, or no package index?); install by hand:" >&2
  echo "  apt-get install -y --no-install-recommends $PACKAGES" >&2
  exit 1
fi
echo "setup_system: not a Debian/Ubuntu system; install the equivalents of these packages with your package" >&2
echo "  manager: $PACKAGES" >&2
exit 1
