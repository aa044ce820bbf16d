#!/usr/bin/env bash
# System packages: Debian's chromium for the HTML report test (`make test`), plus the libraries
# Open3D needs at import for the reference benchmarks (`make bench`: pass "bench").
# Installs what is missing when we are root; otherwise the tests or benchmarks that need them skip.
set -u
want=(chromium)
if [ "${1:-}" = "bench" ]; then want+=(libgl1 libgomp1); fi
missing=()
for pkg in "${want[@]}"; do
  dpkg -s "$pkg" >/dev/null 2>&1 || missing+=("$pkg")
done
[ ${#missing[@]} -eq 0 ] && exit 0
if [ "$(id -u)" != "0" ] || ! command -v apt-get >/dev/null 2>&1; then
  echo "system-deps: missing ${missing[*]} and cannot install here; what needs them will skip" >&2
  exit 0
fi
echo "system-deps: installing ${missing[*]}" >&2
apt-get update -qq >/dev/null && \
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null || \
  echo "system-deps: installing ${missing[*]} failed; what needs them will skip" >&2
exit 0
