# Regenerates the files of this folder with Pillow 13.0.0 + numpy (run here: python make.py).
# Each case: c<i>_in.png (mode L/RGB/RGBA) and c<i>_out.png = Image.resize((w, h), LANCZOS);
# trellis_in.png (RGBA) -> trellis_out.png = TRELLIS preprocess_image after background removal.
import numpy as np
from PIL import Image

rng = np.random.default_rng(0)
H, W = 120, 160
yy, xx = np.mgrid[0:H, 0:W]
rgb = np.stack([(xx * 255 // W), (yy * 255 // H), ((xx + yy) * 3) % 256], -1)
rgb = (rgb + rng.integers(0, 24, rgb.shape)).clip(0, 255).astype(np.uint8)
d = np.sqrt(((xx - 90) / 45.0) ** 2 + ((yy - 60) / 35.0) ** 2)
alpha = (np.clip((1.15 - d) * 4, 0, 1) * 255).astype(np.uint8)
alpha[80:95, 20:35] = 210
src = Image.fromarray(np.concatenate([rgb, alpha[..., None]], -1), "RGBA")
src.save("trellis_in.png")

out = src
a = np.array(out)[:, :, 3]
bbox = np.argwhere(a > 0.8 * 255)
bbox = np.min(bbox[:, 1]), np.min(bbox[:, 0]), np.max(bbox[:, 1]), np.max(bbox[:, 0])
center = (bbox[0] + bbox[2]) / 2, (bbox[1] + bbox[3]) / 2
size = int(max(bbox[2] - bbox[0], bbox[3] - bbox[1]) * 1.2)
bbox = center[0] - size // 2, center[1] - size // 2, center[0] + size // 2, center[1] + size // 2
out = out.crop(bbox).resize((518, 518), Image.Resampling.LANCZOS)
out = np.array(out).astype(np.float32) / 255
out = out[:, :, :3] * out[:, :, 3:4]
Image.fromarray((out * 255).astype(np.uint8)).save("trellis_out.png")

cases = [  # mode, input size, output size, what it covers
    ("RGB", (60, 45), (131, 118), "both up: horizontal first"),
    ("L", (100, 100), (60, 18), "height shrinks > 2x width's pixels: vertical first"),
    ("L", (100, 100), (60, 20), "tie (80 = 2*40): horizontal first"),
    ("RGB", (70, 90), (150, 31), "width up, height down: vertical first"),
    ("RGBA", (90, 80), (80, 12), "RGBa round trip, vertical first"),
    ("RGBA", (40, 70), (97, 83), "RGBa round trip, upscale"),
    ("L", (150, 40), (20, 33), "width shrinks most: horizontal first"),
]
with open("cases.txt", "w") as f:
    for i, (mode, (w0, h0), (w1, h1), what) in enumerate(cases):
        im = src.convert(mode).resize((w0, h0), Image.NEAREST)
        im.save(f"c{i}_in.png")
        im.resize((w1, h1), Image.LANCZOS).save(f"c{i}_out.png")
        f.write(f"{i} {w1} {h1} {what}\n")
