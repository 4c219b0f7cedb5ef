#!/usr/bin/env bash
# Make sure Debian's Chromium is installed for the panel's browser tests (tests/browser/):
# Playwright drives /usr/bin/chromium; `playwright install` is never used (it downloads a
# browser). Installs with apt when run as root (about 40 s, 124 MB); otherwise says what to do.
set -euo pipefail
if [[ -x /usr/bin/chromium ]]; then
  exit 0
fi
if [[ $(id -u) -eq 0 ]] && command -v apt-get > /dev/null; then
  echo "installing Debian's chromium for the browser tests (apt-get) ..."
  export DEBIAN_FRONTEND=noninteractive
  apt-get install -y -q chromium > /dev/null 2>&1 || {
    apt-get update -q > /dev/null && apt-get install -y -q chromium > /dev/null; }
  exit 0
fi
echo "error: /usr/bin/chromium is missing; install Debian's chromium package" \
     "(sudo apt-get install -y chromium) for the panel's browser tests" >&2
exit 1
