"""Textures and materials: the fixed texture pool (skimage photos and procedural patterns, with mip levels,
trilinear lookups and texture bombing) and a scene's material table, which reuses materials across rooms."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from .presets import FACE_U_AXIS, FACE_U_SIGN, FACE_V_AXIS, FACE_V_SIGN, _rng

TEX_SIZE = 512
_PHOTOS = ("astronaut", "brick", "camera", "cat", "chelsea", "coffee", "coins", "grass", "gravel",
           "horse", "moon", "page", "rocket", "text", "hubble_deep_field", "immunohistochemistry",
           "colorwheel", "retina", "stereo_motorcycle", "clock", "cell", "checkerboard")
_GRAY_PHOTOS = {"brick", "camera", "coins", "grass", "gravel", "horse", "moon", "page", "text",
                "clock", "cell", "checkerboard"}
WALLPAPERS = ("brick", "stripes", "coins", "page", "text", "moon", "checkerboard",
              "hubble_deep_field", "cell", "immunohistochemistry", "concrete", "wood")
POSTERS = ("astronaut", "camera", "cat", "chelsea", "coffee", "rocket", "horse", "colorwheel", "retina",
           "stereo_motorcycle", "clock", "page", "text", "hubble_deep_field", "immunohistochemistry",
           "collage0", "collage1", "collage2", "collage3")
FURNITURE_TEXTURES = ("wood", "wood", "wood", "concrete", "gravel", "moon", "immunohistochemistry", "brick")


# Texels per metre of a texture used as a repeated pattern (wallpaper, furniture, floor).
TEX_SCALE = {"text": (600, 1000), "page": (600, 1000), "brick": (180, 320), "checkerboard": (250, 500),
             "coins": (400, 700), "stripes": (200, 400), "concrete": (150, 300), "wood": (300, 500),
             "gravel": (300, 500), "grass": (300, 500), "moon": (250, 450), "cell": (300, 600)}
DEFAULT_TEX_SCALE = (250, 500)


def _load_photo(name: str) -> np.ndarray:
    import skimage.data
    im = skimage.data.stereo_motorcycle()[0] if name == "stereo_motorcycle" else getattr(skimage.data, name)()
    im = np.asarray(im)
    if im.dtype == bool:
        im = cv2.GaussianBlur(im.astype(np.uint8) * 255, (0, 0), 1.0)
    if im.ndim == 2:
        im = np.repeat(im[..., None], 3, -1)
    im = np.ascontiguousarray(im[..., :3]).astype(np.uint8)
    h, w = im.shape[:2]
    s = min(h, w)
    im = im[(h - s) // 2:(h - s) // 2 + s, (w - s) // 2:(w - s) // 2 + s]
    return cv2.resize(im, (TEX_SIZE, TEX_SIZE), interpolation=cv2.INTER_AREA)


def _periodic_noise(rng, beta: float, size: int = TEX_SIZE) -> np.ndarray:
    """Seamless (periodic) noise with a 1/f^beta spectrum, zero mean, unit std."""
    f = np.fft.fftfreq(size)
    fr = np.sqrt(f[:, None] ** 2 + f[None, :] ** 2)
    fr[0, 0] = 1.0
    spec = np.fft.fft2(rng.standard_normal((size, size))) / fr ** beta
    spec[0, 0] = 0
    out = np.real(np.fft.ifft2(spec))
    return out / out.std()


def _to_u8(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0, 1)
    if x.ndim == 2:
        x = np.repeat(x[..., None], 3, -1)
    return np.round(x * 255).astype(np.uint8)


def _procedural_textures(photos: dict) -> dict:
    rng = _rng(2024, "texture-pool")
    S = TEX_SIZE
    y, x = np.mgrid[0:S, 0:S]
    tex = {}
    tex["plaster"] = _to_u8(0.88 + 0.010 * _periodic_noise(rng, 1.5) + 0.004 * _periodic_noise(rng, 0.3))
    tex["carpet"] = _to_u8(0.62 + 0.05 * _periodic_noise(rng, 0.2) + 0.03 * _periodic_noise(rng, 1.5))
    tex["concrete"] = _to_u8(0.62 + 0.07 * _periodic_noise(rng, 1.0) + 0.05 * _periodic_noise(rng, 0.3))
    tiles = np.full((S, S), 0.78)
    n = S // 4
    for i in range(4):
        for j in range(4):
            tiles[i * n:(i + 1) * n, j * n:(j + 1) * n] += 0.025 * rng.standard_normal()
    grout = ((x % n) < 3) | ((y % n) < 3)
    tiles[grout] = 0.55
    tex["floor_tiles"] = _to_u8(tiles + 0.012 * _periodic_noise(rng, 0.5))
    ceil = np.full((S, S), 0.95) + 0.008 * _periodic_noise(rng, 0.3)
    ceil[((x % n) < 2) | ((y % n) < 2)] = 0.8
    tex["ceiling_tiles"] = _to_u8(ceil)
    grain = 0.55 + 0.10 * np.sin(2 * np.pi * (y / S * 12 + 0.15 * _periodic_noise(rng, 2.0))) \
        + 0.05 * _periodic_noise(rng, 0.3)
    tex["wood"] = _to_u8(grain[..., None] * np.array([1.0, 0.74, 0.48]))
    stripes = np.zeros((S, 3))
    pos = 0
    while pos < S:
        w = int(rng.integers(8, 48))
        stripes[pos:pos + w] = 0.55 + 0.4 * rng.random(3)
        pos += w
    tex["stripes"] = _to_u8(stripes[None, :, :] * (1 + 0.01 * _periodic_noise(rng, 0.5))[..., None])
    shelf = np.full((S, S, 3), 0.12)
    for r in range(4):
        top, bottom = r * n, (r + 1) * n - 10
        shelf[bottom:(r + 1) * n] = 0.35
        pos = 0
        while pos < S:
            w = int(rng.integers(6, 22))
            hgt = int(rng.uniform(0.6, 0.95) * (bottom - top))
            col = 0.2 + 0.7 * rng.random(3)
            shelf[bottom - hgt:bottom, pos:pos + w - 1] = col
            if rng.random() < 0.3:
                lab = bottom - hgt + int(0.2 * hgt)
                shelf[lab:lab + 8, pos + 1:pos + w - 2] = 0.9
            pos += w
    tex["bookshelf"] = _to_u8(shelf)
    crop_names = [p for p in _PHOTOS if p not in ("checkerboard", "page", "text")]
    for k in range(4):
        img = np.ones((S, S, 3)) * (0.92 + 0.06 * rng.random(3))
        head = int(S * 0.14)
        img[:head] = 0.2 + 0.6 * rng.random(3)
        img[head // 3:head // 3 + 10, 20:20 + int(rng.integers(150, 400))] = 0.95
        rows, cols = (2, 2) if k % 2 == 0 else (3, 2)
        cell_h, cell_w = (S - head - 20) // rows, (S - 20) // cols
        for r in range(rows):
            for c in range(cols):
                ph = photos[crop_names[int(rng.integers(len(crop_names)))]]
                ch, cw = cell_h - 14, cell_w - 14
                sc = rng.uniform(0.3, 0.8)
                sh, sw = int(S * sc * ch / max(ch, cw)), int(S * sc * cw / max(ch, cw))
                y0, x0 = int(rng.integers(0, S - sh)), int(rng.integers(0, S - sw))
                crop = cv2.resize(ph[y0:y0 + sh, x0:x0 + sw], (cw, ch), interpolation=cv2.INTER_AREA)
                oy, ox = head + 10 + r * cell_h + 7, 10 + c * cell_w + 7
                img[oy:oy + ch, ox:ox + cw] = crop / 255.0
        tex[f"collage{k}"] = _to_u8(img)
    return tex


@dataclass
class TexturePool:
    """All textures, S x S RGB, with mip levels (S, S/2, ..., 4)."""

    names: list
    levels: list  # [(T, S_l, S_l, 3) uint8]

    def __post_init__(self):
        self.index = {n: i for i, n in enumerate(self.names)}
        # RGBA packed into uint32, flat: one 1D gather per tap.
        self.flat = [np.ascontiguousarray(np.concatenate([lv, np.zeros_like(lv[..., :1])], -1))
                     .view(np.uint32).reshape(-1) for lv in self.levels]

    def _bilinear(self, level: int, tid, s, t) -> np.ndarray:
        """Bilinear lookup at one mip level, texture repeated with mirroring."""
        n = TEX_SIZE >> level
        x = s / (1 << level) - 0.5
        y = t / (1 << level) - 0.5
        x0 = np.floor(x)
        y0 = np.floor(y)
        fx = (x - x0).astype(np.float32)[:, None]
        fy = (y - y0).astype(np.float32)[:, None]
        # Mirrored repeat (no seams between tiles); n is a power of 2.
        m = 2 * n - 1
        x0 = x0.astype(np.int64)
        y0 = y0.astype(np.int64)
        x1 = (x0 + 1) & m
        y1 = (y0 + 1) & m
        x0 &= m
        y0 &= m
        x0, x1, y0, y1 = (np.where(c >= n, m - c, c) for c in (x0, x1, y0, y1))
        base = tid.astype(np.int64) * (n * n)
        flat = self.flat[level]
        y0 = base + y0 * n
        y1 = base + y1 * n

        def tap(idx):
            return np.take(flat, idx).view(np.uint8).reshape(-1, 4)[:, :3]

        c = tap(y0 + x0) * ((1 - fx) * (1 - fy))
        c += tap(y0 + x1) * (fx * (1 - fy))
        c += tap(y1 + x0) * ((1 - fx) * fy)
        c += tap(y1 + x1) * (fx * fy)
        return c * np.float32(1 / 255)

    def sample(self, tid, s, t, level) -> np.ndarray:
        """Trilinear lookup: texture ids (N), texel coords (N) at level 0, mip level (N)."""
        out = np.empty((len(tid), 3), np.float32)
        level = np.clip(level, 0, len(self.levels) - 1)
        l0 = np.floor(level).astype(np.int64)
        frac = (level - l0).astype(np.float32)
        for lv in np.unique(l0):
            m = l0 == lv
            c = self._bilinear(int(lv), tid[m], s[m], t[m])
            if lv + 1 < len(self.levels):
                f = frac[m][:, None]
                c = c * (1 - f) + self._bilinear(int(lv) + 1, tid[m], s[m], t[m]) * f
            out[m] = c
        return out


def _bomb(s: np.ndarray, t: np.ndarray, mat: np.ndarray, bombed: np.ndarray):
    """Texture bombing: each TEX_SIZE x TEX_SIZE cell of a tiled material reads the texture at
    its own pseudo-random offset (hash of material and cell).

    A plainly tiled texture repeats with a period of one tile, so matches against the copy one
    period away agree on a pose shifted by that period (a 2-4 m error with a perfect rotation
    and hundreds of inliers). Real repeated textures in InLoc look alike but are not copies:
    bombing keeps the look of the material and breaks the exact translational repetition.
    s, t, mat, bombed: (N,) texel coordinates, material ids, whether the material is tiled.
    """
    cs, ct = np.floor(s / TEX_SIZE).astype(np.int64), np.floor(t / TEX_SIZE).astype(np.int64)
    h = (cs * 73856093) ^ (ct * 19349663) ^ (mat.astype(np.int64) * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    off_s = ((h >> 7) & 1023) * (TEX_SIZE / 1024.0)
    off_t = ((h >> 17) & 1023) * (TEX_SIZE / 1024.0)
    return np.where(bombed, s + off_s, s), np.where(bombed, t + off_t, t)


@lru_cache(maxsize=1)
def texture_pool() -> TexturePool:
    """The fixed texture pool (skimage photos + procedural patterns), identical for all seeds."""
    photos = {name: _load_photo(name) for name in _PHOTOS}
    tex = {**photos, **_procedural_textures(photos)}
    names = sorted(tex)
    level0 = np.stack([tex[n] for n in names], 0)
    levels = [level0]
    while levels[-1].shape[1] > 4:
        prev = levels[-1].astype(np.float32)
        nxt = 0.25 * (prev[:, 0::2, 0::2] + prev[:, 1::2, 0::2] + prev[:, 0::2, 1::2] + prev[:, 1::2, 1::2])
        levels.append(np.round(nxt).astype(np.uint8))
    return TexturePool(names, levels)


# --------------------------------------------------------------------------------------
# Materials
# --------------------------------------------------------------------------------------

class _Materials:
    """Material table of one scene, with reuse across rooms (texture repetition)."""

    def __init__(self, rng, repeat_prob: float):
        self.rng = rng
        self.repeat_prob = repeat_prob
        self.tex, self.scale, self.offset, self.tint, self.textured, self.bombed = [], [], [], [], [], []
        self.used: dict[str, list] = {}

    def add(self, tex: str, scale, tint, textured: bool, offset=None, bombed: bool = True) -> int:
        pool = texture_pool()
        scale = np.broadcast_to(np.asarray(scale, np.float64), (2,))
        if offset is None:
            offset = self.rng.uniform(0, TEX_SIZE, 2)
        self.tex.append(pool.index[tex])
        self.scale.append(scale.copy())
        self.offset.append(np.asarray(offset, np.float64))
        self.tint.append(np.asarray(tint, np.float64))
        self.textured.append(bool(textured))
        self.bombed.append(bool(bombed))
        return len(self.tex) - 1

    def pick(self, category: str, factory):
        """Reuse an item of this category with probability repeat_prob, else make a new one."""
        used = self.used.setdefault(category, [])
        if used and self.rng.random() < self.repeat_prob:
            return used[int(self.rng.integers(len(used)))]
        item = factory()
        used.append(item)
        return item

    def fit(self, tex: str, face: int, lo, hi, tint, textured=True) -> int:
        """A material that maps the whole texture once onto face ``face`` of box (lo, hi)."""
        ua, va = FACE_U_AXIS[face], FACE_V_AXIS[face]
        us, vs = FACE_U_SIGN[face], FACE_V_SIGN[face]
        u0, v0 = min(us * lo[ua], us * hi[ua]), min(vs * lo[va], vs * hi[va])
        su = TEX_SIZE / max(abs(hi[ua] - lo[ua]), 1e-3)
        sv = TEX_SIZE / max(abs(hi[va] - lo[va]), 1e-3)
        return self.add(tex, (su, sv), tint, textured, offset=(-u0 * su, -v0 * sv), bombed=False)

    def arrays(self) -> dict:
        return {"tex": np.array(self.tex, np.int64), "scale": np.array(self.scale),
                "offset": np.array(self.offset), "tint": np.array(self.tint, np.float32),
                "textured": np.array(self.textured, bool), "bombed": np.array(self.bombed, bool)}


def _pale(rng, sat=(0.03, 0.18), val=(0.85, 1.0)) -> np.ndarray:
    hsv = np.uint8([[[rng.integers(0, 180), int(255 * rng.uniform(*sat)), int(255 * rng.uniform(*val))]]])
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0] / 255.0


def _tint_for(rng, tex: str) -> np.ndarray:
    if tex in _GRAY_PHOTOS or tex in ("concrete",):
        return _pale(rng, sat=(0.0, 0.35), val=(0.8, 1.0))
    return np.full(3, rng.uniform(0.85, 1.0))

