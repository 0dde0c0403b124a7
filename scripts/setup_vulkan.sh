#!/usr/bin/env bash
# Provide a CPU Vulkan driver (Mesa lavapipe) for SAPIEN rendering, when no GPU driver is present.
#
# Installs the Vulkan loader (libvulkan1) from the system's apt sources, then downloads lavapipe from the
# backports suite of the same Debian mirror that the system already uses and unpacks it into DEST, with an
# ICD file pointing at it. Nothing else on the system is changed. roboflow4d finds DEST/lvp_icd.json at run
# time (see roboflow4d.rendering), so no environment needs to be sourced.
set -euo pipefail
DEST=$(realpath -m "${1:?usage: setup_vulkan.sh DEST}")

have_gpu_icd() {
  for d in /usr/share/vulkan/icd.d /etc/vulkan/icd.d; do
    ls "$d"/nvidia*.json >/dev/null 2>&1 && return 0
  done
  return 1
}

if [ -f "$DEST/lvp_icd.json" ]; then exit 0; fi
if have_gpu_icd; then echo "GPU Vulkan driver found: lavapipe not needed"; exit 0; fi
if ! command -v apt-get >/dev/null; then
  echo "No GPU Vulkan driver and no apt-get: install a Vulkan driver (e.g. Mesa lavapipe >= 23) yourself." >&2
  exit 1
fi

SUDO=""
[ "$(id -u)" -eq 0 ] || SUDO="sudo"
if ! ldconfig -p | grep -q 'libvulkan.so.1 '; then
  $SUDO apt-get update -qq
  $SUDO apt-get install -y -qq --no-install-recommends libvulkan1
fi

# The Debian mirror and release this machine already uses.
mirror=""
codename=$(. /etc/os-release && echo "${VERSION_CODENAME:-bookworm}")
if [ -f /etc/apt/sources.list.d/debian.sources ]; then
  mirror=$(awk '/^URIs:/ {print $2; exit}' /etc/apt/sources.list.d/debian.sources)
fi
if [ -z "$mirror" ] && [ -f /etc/apt/sources.list ]; then
  mirror=$(awk '$1 == "deb" && $0 !~ /security/ {print $2; exit}' /etc/apt/sources.list)
fi
[ -n "$mirror" ] || { echo "Cannot find a Debian mirror in the apt sources" >&2; exit 1; }

work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
mkdir -p "$work/lists/partial" "$work/debs"
echo "deb $mirror ${codename}-backports main" > "$work/sources.list"
apt_opts=(-o Dir::Etc::SourceList="$work/sources.list" -o Dir::Etc::SourceParts=/dev/null
          -o Dir::State::Lists="$work/lists" -o APT::Sandbox::User=root -qq)
apt-get "${apt_opts[@]}" update
(cd "$work/debs" && apt-get "${apt_opts[@]}" download mesa-vulkan-drivers libdrm2 libdrm-amdgpu1)

mkdir -p "$DEST.partial"
for deb in "$work"/debs/*.deb; do dpkg-deb -x "$deb" "$DEST.partial/root"; done
lib=$(find "$DEST.partial/root" -name libvulkan_lvp.so | head -n 1)
[ -n "$lib" ] || { echo "libvulkan_lvp.so not found in the downloaded packages" >&2; exit 1; }
lib=${lib/#"$DEST.partial"/"$DEST"}
cat > "$DEST.partial/lvp_icd.json" <<JSON
{"file_format_version": "1.0.0", "ICD": {"library_path": "$lib", "api_version": "1.3.0"}}
JSON
rm -rf "$DEST"
mv "$DEST.partial" "$DEST"
echo "lavapipe installed in $DEST"
