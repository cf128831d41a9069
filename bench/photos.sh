#!/usr/bin/env bash
# Real photographs for the benchmarks, at camera resolutions: two KDE Plasma wallpapers
# (photographs: "Colorful Cups" by Dmitri Popov, "Autumn" by RJ Quiralta) from Debian's
# plasma-workspace-wallpapers package (GPL-2+ / LGPL-3, so they are fetched, not committed),
# centre-cropped to each aspect ratio and downscaled (never upscaled) with Lanczos, JPEG q90.
# Idempotent; prints the folder.
#   bench/photos.sh            # -> target/bench-photos/{cups,autumn}-{640x480,1280x720,1920x1080}.jpg
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${SEA_BENCH_PHOTOS:-target/bench-photos}
if [[ -f "$OUT/autumn-1920x1080.jpg" ]]; then
  echo "$OUT"
  exit 0
fi
mkdir -p "$OUT"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
(cd "$tmp" && apt-get download plasma-workspace-wallpapers >/dev/null)
dpkg -x "$tmp"/plasma-workspace-wallpapers_*.deb "$tmp/x"
src="$tmp/x/usr/share/wallpapers"
./scripts/setup-test-venv.sh >&2 # Pillow
.venv-test/bin/python - "$src" "$OUT" <<'PY'
import sys
from pathlib import Path
from PIL import Image
src, out = Path(sys.argv[1]), Path(sys.argv[2])
photos = {"cups": src / "ColorfulCups/contents/images/2560x1600.jpg",
          "autumn": src / "Autumn/contents/images/2560x1600.jpg"}
for name, path in photos.items():
    im = Image.open(path).convert("RGB")
    for w, h in [(640, 480), (1280, 720), (1920, 1080)]:
        W, H = im.size
        scale = max(w / W, h / H)
        assert scale <= 1, "never upscale"
        cw, ch = round(w / scale), round(h / scale)
        box = ((W - cw) // 2, (H - ch) // 2, (W - cw) // 2 + cw, (H - ch) // 2 + ch)
        im.crop(box).resize((w, h), Image.LANCZOS).save(out / f"{name}-{w}x{h}.jpg", quality=90)
PY
echo "$OUT"
