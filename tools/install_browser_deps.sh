#!/usr/bin/env bash
# Install what the glTF export tests need outside Python, idempotently:
#   - Debian `chromium` (headless browser driven by playwright-core), via apt-get when missing;
#   - npm packages pinned in tests/export/browser/package.json (gltf-validator, three, playwright-core)
#     into $FACEREG_NODE_DIR (default ${FACEREG_CACHE:-~/.cache/facereg}/node), never into the repo.
# Re-running is cheap: apt is skipped when /usr/bin/chromium exists, npm when the installed
# package.json matches the repo's. Usage: tools/install_browser_deps.sh [--no-apt]
set -euo pipefail

repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
spec="$repo/tests/export/browser/package.json"
node_dir="${FACEREG_NODE_DIR:-${FACEREG_CACHE:-$HOME/.cache/facereg}/node}"
use_apt=1
[[ "${1:-}" == "--no-apt" ]] && use_apt=0

if [[ $use_apt == 1 && ! -x /usr/bin/chromium ]]; then
    if [[ $(id -u) == 0 ]]; then sudo=""; else sudo="sudo"; fi
    echo "install_browser_deps: installing chromium with apt-get" >&2
    $sudo apt-get update -q
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -q --no-install-recommends chromium
fi

if ! command -v npm >/dev/null; then
    echo "install_browser_deps: npm not found; install nodejs >= 18 (apt-get install nodejs npm)" >&2
    exit 1
fi

mkdir -p "$node_dir"
if cmp -s "$spec" "$node_dir/package.json" && [[ -d "$node_dir/node_modules/three" \
        && -d "$node_dir/node_modules/playwright-core" && -d "$node_dir/node_modules/gltf-validator" ]]; then
    echo "install_browser_deps: npm packages already in $node_dir" >&2
else
    cp "$spec" "$node_dir/package.json"
    lock="$repo/tests/export/browser/package-lock.json"
    if [[ -f "$lock" ]]; then
        cp "$lock" "$node_dir/package-lock.json"
        (cd "$node_dir" && npm ci --no-audit --no-fund --loglevel=error)
    else
        (cd "$node_dir" && npm install --no-audit --no-fund --loglevel=error)
    fi
    echo "install_browser_deps: npm packages installed in $node_dir" >&2
fi
# playwright-core never downloads a browser itself; the tests launch /usr/bin/chromium.
