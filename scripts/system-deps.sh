#!/usr/bin/env bash
# System packages the test suite needs (a headless Chromium for the HTML report test).
# Installs them when missing and we are root; otherwise the tests that need them skip.
set -u
if command -v chromium >/dev/null 2>&1; then exit 0; fi
if [ "$(id -u)" != "0" ] || ! command -v apt-get >/dev/null 2>&1; then
  echo "system-deps: chromium not found and cannot install it here; browser tests will skip" >&2
  exit 0
fi
echo "system-deps: installing chromium (headless browser for the report test)" >&2
apt-get update -qq >/dev/null && \
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null || \
  echo "system-deps: chromium install failed; browser tests will skip" >&2
exit 0
