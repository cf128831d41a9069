#!/usr/bin/env bash
# Writes the image target's real-size seeds (fuzz/seeds/image/photo_*): four scikit-image
# sample photographs, public domain or CC0 (astronaut, rocket: NASA / SpaceX, public
# domain; chelsea: CC0, Stefan van der Walt; coffee: CC0, Rachel Michetti), taken from the
# scikit-image wheel on PyPI, in every encoding the server accepts and the variants that
# exercise the decoders' rarer paths: baseline / progressive / 4:4:4 / grayscale / CMYK
# (Adobe marker) JPEG, a JPEG with a 40 KB EXIF block and a rotation, interlaced (Adam7) and
# 16-bit PNG, palette PNG, 16-bit grayscale TIFF, LZW TIFF, lossy / lossless / animated
# WebP, animated GIF, BMP. Run once; the output is committed.
#   fuzz/make-seeds.sh
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup-venv.sh
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
.venv/bin/pip download -q --no-deps --only-binary=:all: scikit-image==0.26.0 pypng==0.20220715.0 -d "$tmp"
(cd "$tmp" && unzip -q scikit_image-*.whl 'skimage/data/coffee.png' 'skimage/data/chelsea.png' \
  'skimage/data/rocket.jpg' 'skimage/data/astronaut.png')
.venv/bin/python - "$tmp" fuzz/seeds/image <<'PY'
import io, sys
from pathlib import Path
src, out = Path(sys.argv[1]), Path(sys.argv[2])
sys.path.insert(0, str(next(src.glob("pypng-*.whl"))))
import png  # pypng: interlaced and 16-bit RGB PNGs, which PIL does not write
from PIL import Image
data = src / "skimage" / "data"
coffee = Image.open(data / "coffee.png").convert("RGB")        # 600x400
chelsea = Image.open(data / "chelsea.png").convert("RGB")      # 451x300
rocket = Image.open(data / "rocket.jpg").convert("RGB")        # 427x640
astro = Image.open(data / "astronaut.png").convert("RGB").resize((320, 320))
def save(name, im, fmt, **kw):
    im.save(out / f"photo_{name}", fmt, **kw)
save("coffee_baseline.jpg", coffee, "JPEG", quality=90)
save("coffee_progressive.jpg", coffee, "JPEG", quality=90, progressive=True)
save("chelsea_444.jpg", chelsea, "JPEG", quality=95, subsampling=0)
save("rocket_gray.jpg", rocket.convert("L"), "JPEG", quality=85)
save("chelsea_cmyk.jpg", chelsea.convert("CMYK"), "JPEG", quality=90)
exif = Image.Exif()
exif[0x0112] = 6                      # orientation: rotate 90
exif[0x9286] = b"ASCII\0\0\0" + b"x" * 40000   # UserComment: a 40 KB EXIF block
save("rocket_exif_rotated.jpg", rocket, "JPEG", quality=80, exif=exif.tobytes())
def pypng(name, im, **kw):
    w, h = im.size
    rows = [list(im.tobytes()[y * w * 3:(y + 1) * w * 3]) for y in range(h)]
    if kw.pop("sixteen", False):
        rows = [[v * 257 for v in r] for r in rows]
        kw["bitdepth"] = 16
    with open(out / f"photo_{name}", "wb") as f:
        png.Writer(w, h, greyscale=False, **kw).write(f, rows)
pypng("chelsea_interlaced.png", chelsea.resize((300, 200)), interlace=True)
pypng("astronaut_16bit.png", astro.resize((200, 200)), sixteen=True)
save("coffee_palette.png", coffee.quantize(64), "PNG")
save("rocket_gray16.tif", rocket.resize((256, 384)).convert("I;16"), "TIFF")
save("chelsea_lzw.tif", chelsea.resize((300, 200)), "TIFF", compression="tiff_lzw")
save("coffee_lossy.webp", coffee, "WEBP", quality=80)
save("chelsea_lossless.webp", chelsea, "WEBP", lossless=True)
frames = [astro.resize((200, 200)).rotate(a) for a in (0, 30, 60)]
frames[0].save(out / "photo_astronaut_animated.webp", "WEBP", save_all=True, append_images=frames[1:], duration=100)
frames[0].save(out / "photo_astronaut_animated.gif", "GIF", save_all=True, append_images=frames[1:], duration=100, loop=0)
save("chelsea.bmp", chelsea.resize((226, 150)), "BMP")
for p in sorted(out.glob("photo_*")):
    print(f"{p.name}: {p.stat().st_size} bytes")
PY
