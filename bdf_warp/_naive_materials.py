"""Naive numpy references for ``bdf_warp.materials`` (loops and dicts; for tests only)."""
from __future__ import annotations

import numpy as np

_WRAP = {"repeat": lambda x, n: x % n, "clamp": lambda x, n: np.clip(x, 0, n - 1),
         "mirror": lambda x, n: np.where((x % (2 * n)) >= n, 2 * n - 1 - (x % (2 * n)), x % (2 * n))}


def bilinear(img: np.ndarray, uv: np.ndarray, wrap=("repeat", "repeat")) -> np.ndarray:
    """(P, 4) bilinear samples of an (H, W, 4) image at uv (v up, texel centres at half-integers)."""
    h, w = img.shape[:2]
    fx = uv[:, 0] * w - 0.5
    fy = (1.0 - uv[:, 1]) * h - 0.5
    x0 = np.floor(fx).astype(np.int64)
    y0 = np.floor(fy).astype(np.int64)
    ax = (fx - x0)[:, None]
    ay = (fy - y0)[:, None]
    xa, xb = _WRAP[wrap[0]](x0, w), _WRAP[wrap[0]](x0 + 1, w)
    ya, yb = _WRAP[wrap[1]](y0, h), _WRAP[wrap[1]](y0 + 1, h)
    top = img[ya, xa] * (1 - ax) + img[ya, xb] * ax
    bot = img[yb, xa] * (1 - ax) + img[yb, xb] * ax
    return top * (1 - ay) + bot * ay


def attributes_at(src, faces: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """(P, 6) attributes of a MaterialSource at faces (P,) and barycentrics (P, 3)."""
    out = np.zeros((len(faces), 6), np.float64)
    tri = src.faces[faces]
    uv = np.einsum("pk,pkd->pd", bary, src.uvs[tri].astype(np.float64))
    col = np.einsum("pk,pkd->pd", bary, src.colors[tri].astype(np.float64))
    mats = src.face_material[faces]
    for m_id in np.unique(mats):
        sel = mats == m_id
        m = src.materials[m_id]
        base = np.tile(np.asarray(m.base_color, np.float64), (sel.sum(), 1))
        if m.base_texture is not None:
            base = base * bilinear(m.base_texture.astype(np.float64), uv[sel], m.wrap)
        base = base * col[sel]
        metal = np.full(sel.sum(), m.metallic, np.float64)
        rough = np.full(sel.sum(), m.roughness, np.float64)
        if m.mr_texture is not None:
            s = bilinear(m.mr_texture.astype(np.float64), uv[sel], m.wrap)
            rough, metal = rough * s[:, 1], metal * s[:, 2]
        out[sel] = np.column_stack([base[:, :3], metal, rough, base[:, 3]])
    return out


def subdivision_samples(k: int) -> np.ndarray:
    """(k^2, 3) barycentrics of the centroids of a triangle's k x k congruent sub-triangles."""
    out = []
    for r in range(k):
        for c in range(r + 1):        # upward: (r, c), (r+1, c), (r+1, c+1)
            out.append(((3 * r + 2) / 3, (3 * c + 1) / 3))
        for c in range(r):            # downward: (r, c), (r, c+1), (r+1, c+1)
            out.append(((3 * r + 1) / 3, (3 * c + 2) / 3))
    rc = np.asarray(out, np.float64) / k
    b1, b2 = rc[:, 0] - rc[:, 1], rc[:, 1]
    return np.column_stack([1 - b1 - b2, b1, b2])


def encode_materials_naive(src, grid, spacing: float = 0.5, max_k: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """(N, 6) area-weighted voxel means and (N,) weights (0: no sample; fill not applied)."""
    coords = grid.coords.cpu().numpy()
    index = {tuple(c): i for i, c in enumerate(coords)}
    h = float(grid.voxel_size[0])
    lo = grid.aabb[0].numpy().astype(np.float64)
    sums = np.zeros((len(coords), 6))
    wts = np.zeros(len(coords))
    v = src.vertices.astype(np.float64)
    for t, (a, b, c) in enumerate(src.faces):
        pa, pb, pc = v[a], v[b], v[c]
        e = max(np.linalg.norm(pb - pa), np.linalg.norm(pc - pb), np.linalg.norm(pa - pc))
        k = int(min(max(np.ceil(e / (spacing * h)), 1), max_k))
        bary = subdivision_samples(k)
        # positions in float32, as the kernel computes them (voxel choice at a plane is rounding)
        b32 = bary.astype(np.float32)
        p32 = src.vertices[[a, b, c]]
        pts = (p32[0] * b32[:, :1] + p32[1] * b32[:, 1:2]) + p32[2] * b32[:, 2:3]
        area = 0.5 * np.linalg.norm(np.cross(pb - pa, pc - pa)) / (k * k)
        att = attributes_at(src, np.full(len(bary), t), bary)
        cells = np.floor((pts - lo.astype(np.float32)) * np.float32(1.0 / h)).astype(np.int64)
        for cell, at in zip(map(tuple, cells), att):
            i = index.get(cell)
            if i is not None:
                sums[i] += max(area, 1e-30) * at
                wts[i] += max(area, 1e-30)
    mean = np.where(wts[:, None] > 0, sums / np.maximum(wts, 1e-300)[:, None], 0.0)
    return mean.clip(0, 1), wts


def trilinear_naive(coords: np.ndarray, attr: np.ndarray, lo: np.ndarray, h: float, points: np.ndarray) -> np.ndarray:
    """Sparse trilinear lookup with renormalised weights (no nearest fallback)."""
    index = {tuple(c): i for i, c in enumerate(coords)}
    out = np.zeros((len(points), attr.shape[1]))
    for p_i, p in enumerate(points):
        g = (p - lo) / h - 0.5
        base = np.floor(g).astype(np.int64)
        f = g - base
        tot = 0.0
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    i = index.get((base[0] + dx, base[1] + dy, base[2] + dz))
                    if i is None:
                        continue
                    w = (f[0] if dx else 1 - f[0]) * (f[1] if dy else 1 - f[1]) * (f[2] if dz else 1 - f[2]) + 1e-12
                    out[p_i] += w * attr[i]
                    tot += w
        if tot > 0:
            out[p_i] /= tot
    return out
