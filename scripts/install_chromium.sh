#!/usr/bin/env bash
# Debian's chromium for the viewer's browser test (tests/test_view.py), once: nothing to do when
# /usr/bin/chromium is there.  Needs root and apt-get (CI has both); elsewhere it says why it
# cannot, and the browser test then skips with that reason (it fails under CI=true).
set -euo pipefail
if [ -x /usr/bin/chromium ]; then
  exit 0
fi
if ! command -v apt-get >/dev/null 2>&1 || [ "$(id -u)" != 0 ]; then
  echo "install_chromium.sh: no apt-get or not root: chromium not installed (the browser test will skip)" >&2
  exit 0
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq chromium >/dev/null
/usr/bin/chromium --version
