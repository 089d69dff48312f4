#!/usr/bin/env bash
# End-to-end test of the dashboard in headless Chromium, for CI and by hand:
#   tests/browser/run.sh
# Installs what is missing (Debian's chromium with apt-get, playwright-core from the npm
# registry with `npm ci`; no browser is downloaded), builds the server, runs the test with
# node's test runner. The screenshot is saved to the target directory's dashboard.png. Exits
# non-zero on failure.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"

as_root() {
  if [ "$(id -u)" -eq 0 ]; then "$@"; else sudo "$@"; fi
}

if [ ! -x /usr/bin/chromium ]; then
  echo "installing Debian's chromium" >&2
  as_root apt-get update -qq
  as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
fi
if ! command -v node >/dev/null || ! command -v npm >/dev/null; then
  echo "installing nodejs and npm" >&2
  as_root apt-get update -qq
  as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq nodejs npm >/dev/null
fi

cd "$here"
if [ ! -f node_modules/playwright-core/package.json ] \
  || ! grep -q "\"version\": \"$(node -p 'require("./package.json").devDependencies["playwright-core"]')\"" \
    node_modules/playwright-core/package.json; then
  echo "installing playwright-core (npm ci)" >&2
  PLAYWRIGHT_SKIP_BROWSER_DOWNLOAD=1 npm ci --no-audit --no-fund --loglevel=error
fi

target="$("$root/scripts/target-dir")"
if [ -z "${ROVLAB_SERVER_BIN:-}" ]; then
  # A no-op when the binary is up to date.
  (cd "$root" && cargo build -p rovlab-server --bin rovlab-server)
  export ROVLAB_SERVER_BIN="$target/debug/rovlab-server"
fi
export ROVLAB_SCREENSHOT="${ROVLAB_SCREENSHOT:-$target/dashboard.png}"

node --test --test-reporter=spec "$here/dashboard.test.mjs"
echo "screenshot: $ROVLAB_SCREENSHOT" >&2
