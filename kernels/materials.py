"""Material kernels: surface samples -> per-voxel PBR attributes, and sparse trilinear lookups.

Attribute layout (TRELLIS.2's 6 material channels): base colour RGB, metallic, roughness, alpha,
all in [0, 1] (colour as stored in the texture, i.e. sRGB-encoded).

Encode is count -> scan -> write: each triangle is cut into ``k^2`` congruent sub-triangles
(``k`` from its longest edge and the sample spacing), one sample at each sub-triangle's centroid,
weighted by its area; a sample adds its weighted attributes into the voxel that contains it.
"""
import warp as wp

from .sparse_hash import find_segment, find_voxel

# no FMA contraction, so CUDA rounds as the CPU backend does, and no adjoints (forward-only)
wp.set_module_options({"fuse_fp": False, "enable_backward": False})

WRAP_REPEAT = wp.constant(0)
WRAP_CLAMP = wp.constant(1)
WRAP_MIRROR = wp.constant(2)


@wp.func
def wrap_texel(x: int, n: int, mode: int) -> int:
    if mode == WRAP_CLAMP:
        return wp.clamp(x, 0, n - 1)
    if mode == WRAP_MIRROR:
        p = 2 * n
        m = ((x % p) + p) % p
        if m >= n:
            m = p - 1 - m
        return m
    return ((x % n) + n) % n


@wp.func
def texel(pixels: wp.array(dtype=wp.vec4), off: int, w: int, x: int, y: int) -> wp.vec4:
    return pixels[off + y * w + x]


@wp.func
def sample_texture(pixels: wp.array(dtype=wp.vec4), tex: wp.array2d(dtype=wp.int32), t: int,
                   uv: wp.vec2) -> wp.vec4:
    """Bilinear lookup of texture ``t`` at ``uv`` (trimesh's convention: v up, row 0 at v = 1).

    ``tex[t] = (offset, width, height, wrap_s, wrap_t)``; texel centres sit at half-integers.
    """
    off = tex[t, 0]
    w = tex[t, 1]
    h = tex[t, 2]
    fx = uv[0] * float(w) - 0.5
    fy = (1.0 - uv[1]) * float(h) - 0.5
    x0f = wp.floor(fx)
    y0f = wp.floor(fy)
    ax = fx - x0f
    ay = fy - y0f
    x0 = int(x0f)
    y0 = int(y0f)
    xa = wrap_texel(x0, w, tex[t, 3])
    xb = wrap_texel(x0 + 1, w, tex[t, 3])
    ya = wrap_texel(y0, h, tex[t, 4])
    yb = wrap_texel(y0 + 1, h, tex[t, 4])
    top = texel(pixels, off, w, xa, ya) * (1.0 - ax) + texel(pixels, off, w, xb, ya) * ax
    bot = texel(pixels, off, w, xa, yb) * (1.0 - ax) + texel(pixels, off, w, xb, yb) * ax
    return top * (1.0 - ay) + bot * ay


@wp.func
def surface_attributes(f: int, b0: float, b1: float, b2: float,
                       faces: wp.array2d(dtype=wp.int32), uvs: wp.array(dtype=wp.vec2),
                       colors: wp.array(dtype=wp.vec4), face_material: wp.array(dtype=wp.int32),
                       mat_factors: wp.array2d(dtype=wp.float32), mat_tex: wp.array2d(dtype=wp.int32),
                       pixels: wp.array(dtype=wp.vec4), tex: wp.array2d(dtype=wp.int32)) -> wp.spatial_vector:
    """The 6 attributes of face ``f`` at barycentrics (b0, b1, b2).

    ``mat_factors[m] = (r, g, b, a, metallic, roughness)``; ``mat_tex[m] = (base colour texture,
    metallic-roughness texture)``, -1 for none. Vertex colours multiply the base colour.
    """
    i0 = faces[f, 0]
    i1 = faces[f, 1]
    i2 = faces[f, 2]
    m = face_material[f]
    uv = uvs[i0] * b0 + uvs[i1] * b1 + uvs[i2] * b2
    c = colors[i0] * b0 + colors[i1] * b1 + colors[i2] * b2
    base = wp.vec4(mat_factors[m, 0], mat_factors[m, 1], mat_factors[m, 2], mat_factors[m, 3])
    tb = mat_tex[m, 0]
    if tb >= 0:
        base = wp.cw_mul(base, sample_texture(pixels, tex, tb, uv))
    base = wp.cw_mul(base, c)
    metallic = mat_factors[m, 4]
    rough = mat_factors[m, 5]
    tm = mat_tex[m, 1]
    if tm >= 0:
        s = sample_texture(pixels, tex, tm, uv)
        rough = rough * s[1]            # glTF: roughness in G, metallic in B
        metallic = metallic * s[2]
    return wp.spatial_vector(base[0], base[1], base[2], metallic, rough, base[3])


@wp.kernel
def triangle_sample_counts_kernel(verts: wp.array(dtype=wp.vec3), faces: wp.array2d(dtype=wp.int32),
                                  spacing: float, max_k: int, k_out: wp.array(dtype=wp.int32),
                                  counts: wp.array(dtype=wp.int32)):
    f = wp.tid()
    a = verts[faces[f, 0]]
    b = verts[faces[f, 1]]
    c = verts[faces[f, 2]]
    e = wp.max(wp.length(b - a), wp.max(wp.length(c - b), wp.length(a - c)))
    k = wp.clamp(int(wp.ceil(e / spacing)), 1, max_k)
    k_out[f] = k
    counts[f] = k * k


@wp.kernel
def sample_to_voxels_kernel(verts: wp.array(dtype=wp.vec3), faces: wp.array2d(dtype=wp.int32),
                            k_of: wp.array(dtype=wp.int32), offsets: wp.array(dtype=wp.int32), n_faces: int,
                            uvs: wp.array(dtype=wp.vec2), colors: wp.array(dtype=wp.vec4),
                            face_material: wp.array(dtype=wp.int32), mat_factors: wp.array2d(dtype=wp.float32),
                            mat_tex: wp.array2d(dtype=wp.int32), pixels: wp.array(dtype=wp.vec4),
                            tex: wp.array2d(dtype=wp.int32),
                            keys: wp.array(dtype=wp.int64), n_vox: int, lo: wp.vec3, inv_h: float, res: int,
                            sums: wp.array2d(dtype=wp.float32), weights: wp.array(dtype=wp.float32),
                            outside: wp.array(dtype=wp.int32)):
    s = wp.tid()
    f = find_segment(offsets, n_faces, s)
    k = k_of[f]
    j = s - offsets[f]
    # sub-triangle j of the k x k subdivision: row r holds 2r + 1 of them, upward ones at even q
    r = int(wp.floor(wp.sqrt(float(j))))
    while r * r > j:
        r -= 1
    while (r + 1) * (r + 1) <= j:
        r += 1
    q = j - r * r
    col = q // 2
    fk = float(k)
    # lattice coordinates (along edge 0->1 "down" rows, along 1->2 across): point (row, col)
    u = float(0.0)
    w = float(0.0)
    if q % 2 == 0:      # upward: (r, c), (r+1, c), (r+1, c+1)
        u = (3.0 * float(r) + 2.0) / 3.0
        w = (3.0 * float(col) + 1.0) / 3.0
    else:               # downward: (r, c), (r, c+1), (r+1, c+1)
        u = (3.0 * float(r) + 1.0) / 3.0
        w = (3.0 * float(col) + 2.0) / 3.0
    b1 = (u - w) / fk
    b2 = w / fk
    b0 = 1.0 - b1 - b2
    a = verts[faces[f, 0]]
    b = verts[faces[f, 1]]
    c = verts[faces[f, 2]]
    p = a * b0 + b * b1 + c * b2
    area = 0.5 * wp.length(wp.cross(b - a, c - a)) / (fk * fk)
    g = (p - lo) * inv_h
    v = find_voxel(keys, n_vox, int(wp.floor(g[0])), int(wp.floor(g[1])), int(wp.floor(g[2])), res)
    if v < 0:
        wp.atomic_add(outside, 0, 1)
        return
    att = surface_attributes(f, b0, b1, b2, faces, uvs, colors, face_material, mat_factors, mat_tex, pixels, tex)
    wt = wp.max(area, 1.0e-30)
    for ch in range(6):
        wp.atomic_add(sums, v, ch, wt * att[ch])
    wp.atomic_add(weights, v, wt)


@wp.kernel
def fill_unsampled_kernel(mesh: wp.uint64, coords: wp.array2d(dtype=wp.int32), lo: wp.vec3, h: float,
                          faces: wp.array2d(dtype=wp.int32), uvs: wp.array(dtype=wp.vec2),
                          colors: wp.array(dtype=wp.vec4), face_material: wp.array(dtype=wp.int32),
                          mat_factors: wp.array2d(dtype=wp.float32), mat_tex: wp.array2d(dtype=wp.int32),
                          pixels: wp.array(dtype=wp.vec4), tex: wp.array2d(dtype=wp.int32),
                          sums: wp.array2d(dtype=wp.float32), weights: wp.array(dtype=wp.float32),
                          filled: wp.array(dtype=wp.int32)):
    """Voxels no sample landed in take the attributes of the surface point nearest their centre."""
    v = wp.tid()
    if weights[v] > 0.0:
        return
    centre = lo + wp.vec3(float(coords[v, 0]) + 0.5, float(coords[v, 1]) + 0.5, float(coords[v, 2]) + 0.5) * h
    q = wp.mesh_query_point_no_sign(mesh, centre, 1.0e30)
    if not q.result:
        return
    bu = q.u
    bv = q.v
    att = surface_attributes(q.face, bu, bv, 1.0 - bu - bv, faces, uvs, colors, face_material, mat_factors,
                             mat_tex, pixels, tex)
    for ch in range(6):
        sums[v, ch] = att[ch]
    weights[v] = 1.0
    wp.atomic_add(filled, 0, 1)


@wp.kernel
def normalize_attributes_kernel(sums: wp.array2d(dtype=wp.float32), weights: wp.array(dtype=wp.float32),
                                out: wp.array2d(dtype=wp.float32)):
    v = wp.tid()
    wt = weights[v]
    for ch in range(6):
        x = float(0.0)
        if wt > 0.0:
            x = sums[v, ch] / wt
        out[v, ch] = wp.clamp(x, 0.0, 1.0)


@wp.kernel
def trilinear_attributes_kernel(points: wp.array(dtype=wp.vec3), keys: wp.array(dtype=wp.int64), n_vox: int,
                                lo: wp.vec3, inv_h: float, res: int, attr: wp.array2d(dtype=wp.float32),
                                width: int, out: wp.array2d(dtype=wp.float32), missing: wp.array(dtype=wp.int32)):
    """Attributes at points, trilinear over the voxel centres present (weights renormalised);
    a point with none of its 8 corners present takes the nearest present voxel of its 3^3
    neighbourhood, and with none there it gets 0 and is counted in ``missing``."""
    i = wp.tid()
    g = points[i] * inv_h - lo * inv_h - wp.vec3(0.5, 0.5, 0.5)
    x0 = int(wp.floor(g[0]))
    y0 = int(wp.floor(g[1]))
    z0 = int(wp.floor(g[2]))
    fx = g[0] - float(x0)
    fy = g[1] - float(y0)
    fz = g[2] - float(z0)
    total = float(0.0)
    for c in range(8):
        dx = c & 1
        dy = (c >> 1) & 1
        dz = (c >> 2) & 1
        v = find_voxel(keys, n_vox, x0 + dx, y0 + dy, z0 + dz, res)
        if v >= 0:
            wx = wp.where(dx == 1, fx, 1.0 - fx)
            wy = wp.where(dy == 1, fy, 1.0 - fy)
            wz = wp.where(dz == 1, fz, 1.0 - fz)
            wt = wx * wy * wz + 1.0e-12
            total += wt
            for ch in range(width):
                out[i, ch] = out[i, ch] + wt * attr[v, ch]
    if total > 0.0:
        for ch in range(width):
            out[i, ch] = out[i, ch] / total
        return
    # nearest present voxel centre in the 3^3 block around the containing voxel
    cx = int(wp.floor(g[0] + 0.5))
    cy = int(wp.floor(g[1] + 0.5))
    cz = int(wp.floor(g[2] + 0.5))
    best = int(-1)
    best_d = float(1.0e30)
    for c in range(27):
        ox = c % 3 - 1
        oy = (c // 3) % 3 - 1
        oz = c // 9 - 1
        v = find_voxel(keys, n_vox, cx + ox, cy + oy, cz + oz, res)
        if v >= 0:
            d = wp.length(wp.vec3(float(cx + ox) - g[0], float(cy + oy) - g[1], float(cz + oz) - g[2]))
            if d < best_d:
                best_d = d
                best = v
    if best >= 0:
        for ch in range(width):
            out[i, ch] = attr[best, ch]
    else:
        wp.atomic_add(missing, 0, 1)


@wp.kernel
def rasterize_uv_kernel(uvs: wp.array(dtype=wp.vec2), pos: wp.array(dtype=wp.vec3), faces: wp.array2d(dtype=wp.int32),
                        size: int, texel_pos: wp.array(dtype=wp.vec3), texel_face: wp.array(dtype=wp.int32)):
    """One thread per triangle: write the 3D point of every texel centre its UV triangle covers
    (atlas charts do not overlap, so each texel has at most one writer; row 0 is v = 1)."""
    f = wp.tid()
    a = uvs[faces[f, 0]] * float(size)
    b = uvs[faces[f, 1]] * float(size)
    c = uvs[faces[f, 2]] * float(size)
    a = wp.vec2(a[0], float(size) - a[1])
    b = wp.vec2(b[0], float(size) - b[1])
    c = wp.vec2(c[0], float(size) - c[1])
    det = (b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1])
    if wp.abs(det) < 1.0e-12:
        return
    x_lo = wp.max(int(wp.floor(wp.min(a[0], wp.min(b[0], c[0])))), 0)
    x_hi = wp.min(int(wp.ceil(wp.max(a[0], wp.max(b[0], c[0])))), size - 1)
    y_lo = wp.max(int(wp.floor(wp.min(a[1], wp.min(b[1], c[1])))), 0)
    y_hi = wp.min(int(wp.ceil(wp.max(a[1], wp.max(b[1], c[1])))), size - 1)
    pa = pos[faces[f, 0]]
    pb = pos[faces[f, 1]]
    pc = pos[faces[f, 2]]
    for y in range(y_lo, y_hi + 1):
        for x in range(x_lo, x_hi + 1):
            px = float(x) + 0.5
            py = float(y) + 0.5
            w1 = ((px - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (py - a[1])) / det
            w2 = ((b[0] - a[0]) * (py - a[1]) - (px - a[0]) * (b[1] - a[1])) / det
            w0 = 1.0 - w1 - w2
            eps = -1.0e-6
            if w0 >= eps and w1 >= eps and w2 >= eps:
                texel_pos[y * size + x] = pa * w0 + pb * w1 + pc * w2
                texel_face[y * size + x] = f


@wp.kernel
def closest_point_kernel(mesh: wp.uint64, points: wp.array(dtype=wp.vec3), face: wp.array(dtype=wp.int32),
                         bary: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    q = wp.mesh_query_point_no_sign(mesh, points[i], 1.0e30)
    if q.result:
        face[i] = q.face
        bary[i] = wp.vec3(q.u, q.v, 1.0 - q.u - q.v)
    else:
        face[i] = -1
