#!/usr/bin/env bash
# Debian packages the project needs: Open3D links libusb; its headless renderer needs Vulkan (Mesa);
# a C compiler builds fluidsim's CPU thread pool and tfn's native kernels on first use.
set -euo pipefail
pkgs=(libusb-1.0-0 libvulkan1 mesa-vulkan-drivers gcc libc6-dev)
missing=()
if ! command -v dpkg >/dev/null 2>&1; then
  echo "install_system_deps: not a Debian-like system; make sure these are installed: ${pkgs[*]}" >&2
  exit 0
fi
for p in "${pkgs[@]}"; do
  dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
[ ${#missing[@]} -eq 0 ] && exit 0
if [ "$(id -u)" -eq 0 ]; then
  echo "install_system_deps: installing ${missing[*]}"
  DEBIAN_FRONTEND=noninteractive apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}"
else
  echo "install_system_deps: missing Debian packages. Run once:" >&2
  echo "    sudo apt-get install -y ${missing[*]}" >&2
  exit 1
fi
