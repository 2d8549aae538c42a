#!/usr/bin/env bash
# System libraries orchard-yield needs: Open3D's (libusb-1.0-0, libgl1, libegl1, libgomp1).
# Optional: chromium, used only by the HTML report's browser test (skipped when absent).
set -u
required=(libusb-1.0-0 libgl1 libegl1 libgomp1)
optional=(chromium)
missing=()
for p in "${required[@]}"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
missing_opt=()
if [ "${ORCHARD_YIELD_SKIP_OPTIONAL:-0}" != "1" ]; then
  for p in "${optional[@]}"; do dpkg -s "$p" >/dev/null 2>&1 || missing_opt+=("$p"); done
fi
if ! command -v dpkg >/dev/null 2>&1; then
  echo "note: not a Debian/Ubuntu system; make sure these are installed: ${required[*]}" >&2
  exit 0
fi
[ ${#missing[@]} -eq 0 ] && [ ${#missing_opt[@]} -eq 0 ] && exit 0
if [ "$(id -u)" != "0" ]; then
  if [ ${#missing[@]} -gt 0 ]; then
    echo "error: missing system libraries. Run as root:  apt-get install -y ${missing[*]}  then rerun make." >&2
    exit 1
  fi
  echo "note: optional ${missing_opt[*]} not installed (browser test of the HTML report will be skipped)" >&2
  exit 0
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq >/dev/null 2>&1 || true
if [ ${#missing[@]} -gt 0 ]; then
  apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null || {
    echo "error: apt-get could not install ${missing[*]}" >&2; exit 1; }
fi
if [ ${#missing_opt[@]} -gt 0 ]; then
  apt-get install -y -qq --no-install-recommends "${missing_opt[@]}" >/dev/null 2>&1 ||
    echo "note: optional ${missing_opt[*]} could not be installed; its test will be skipped" >&2
fi
exit 0
