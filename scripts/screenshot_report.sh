#!/usr/bin/env bash
# Screenshot report.html in headless Chromium, to check that the figures show.
#
#   scripts/screenshot_report.sh [OUT_PNG] [SCENARIO]
#
# Runs `khop run` (the paper's scenario by default) into a temporary folder,
# opens its report.html from file:// in headless Chromium and saves a PNG
# (default docs/img/report.png, downscaled to 600 px wide).  Chromium comes
# from Debian's packages (apt-get, as root) when it is missing; it is never
# downloaded any other way.  The browser is told not to touch the network.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
OUT_PNG="${1:-$ROOT/docs/img/report.png}"
SCENARIO="${2:-}"
KHOP="$ROOT/.venv/bin/khop"
PY="$ROOT/.venv/bin/python"
WIDTH=1200
HEIGHT=2400

browser="$(command -v chromium || command -v chromium-browser || true)"
if [[ -z "$browser" ]]; then
    if [[ "$(id -u)" != 0 ]]; then
        echo "screenshot_report: chromium is missing; install it as root: apt-get install chromium" >&2
        exit 1
    fi
    echo "screenshot_report: installing Debian's chromium" >&2
    apt-get update
    DEBIAN_FRONTEND=noninteractive apt-get install -y chromium
    browser="$(command -v chromium)"
fi

work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
"$KHOP" run ${SCENARIO:+"$SCENARIO"} --out "$work/run" --quiet

mkdir -p "$work/profile"
raw="$work/report-full.png"
# A fresh profile and no background services: nothing leaves the machine.
"$browser" --headless --no-sandbox --disable-gpu --disable-quic --no-first-run \
    --disable-background-networking --disable-component-update --disable-sync \
    --user-data-dir="$work/profile" --hide-scrollbars \
    --screenshot="$raw" --window-size="$WIDTH,$HEIGHT" \
    "file://$work/run/report.html" 2>"$work/chromium.log" || {
    cat "$work/chromium.log" >&2
    exit 1
}

mkdir -p "$(dirname "$OUT_PNG")"
# Downscale by half (Pillow comes with matplotlib) to keep the file small.
"$PY" - "$raw" "$OUT_PNG" <<'EOF'
import sys
from PIL import Image

src, dst = sys.argv[1], sys.argv[2]
with Image.open(src) as im:
    im = im.convert("RGB")
    im = im.resize((im.width // 2, im.height // 2), Image.LANCZOS)
    im.quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(dst, optimize=True)
EOF
echo "wrote $OUT_PNG"
