#!/usr/bin/env bash
# Debian's EGL/Mesa libraries for the realistic renderer (MuJoCo offscreen on the CPU: Mesa's
# llvmpipe through EGL, OSMesa as the fallback). Without them the lab and the tests use the
# flat renderer and say so.
set -euo pipefail
PACKAGES="libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 libosmesa6"
missing=""
for p in $PACKAGES; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing="$missing $p"
done
if [ -z "$missing" ]; then exit 0; fi
if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null; then
  echo "install_gl: missing$missing and not root on Debian; realistic images fall back to the flat renderer" >&2
  exit 0
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq >/dev/null
apt-get install -y -qq --no-install-recommends $missing >/dev/null
