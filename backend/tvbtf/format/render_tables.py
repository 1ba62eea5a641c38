"""What a renderer needs to evaluate a package like the reference decoder, as texture data.

Pure numpy, shared verbatim with the Blender extension (which bakes these into one float
image, the atlas) and checked against tvbtf.package.decode by tests that replay the shader's
arithmetic on the atlas itself (tests/test_render_tables.py).

Angular interpolation in a shader: the decoder's spherical barycentric weights are linear in
the direction inside each triangle, w = clip(M_t d) / sum, with M_t the inverse of the
triangle's vertex matrix; outside the measured cap they are the weights of the nearest
boundary arc, again linear in d (the pseudo-inverse of the arc's two vertices, a zero third
row). So a renderer needs, per direction, only which *cell* (triangle or boundary arc) it is
in: a cell-id map over the hemisphere (azimuthal equidistant), looked up nearest, plus a table of each
cell's three weight rows and vertex indices. Near a cell border the map may name the
neighbour; its weights there differ from the right ones by the map's resolution times the
change of slope across the edge, and vanish on the edge itself (the interpolation is
continuous), which keeps the error far below the 1 % agreement the shaders are held to.
"""

from __future__ import annotations

import numpy as np

from .interp import SphericalInterpolator, normalize, ramp_weight
from .schema import has_normal_map

ID_MAP_SIZE = 512


def interpolation_cells(vectors: np.ndarray, triangles: np.ndarray):
    """(cells, 3, 3) weight rows and (cells, 3) vertex indices: the triangles, then one cell per
    boundary arc (rows: pseudo-inverse of its two vertices, then zeros; third vertex = first)."""
    si = SphericalInterpolator(vectors, triangles)
    rows = [si._inverse]
    verts = [si.triangles]
    pinv = si._edge_pinv  # (e, 2, 3)
    edge_rows = np.concatenate([pinv, np.zeros((len(pinv), 1, 3))], axis=1)
    rows.append(edge_rows)
    verts.append(np.stack([si.boundary[:, 0], si.boundary[:, 1], si.boundary[:, 0]], axis=1))
    return np.concatenate(rows).astype(np.float64), np.concatenate(verts).astype(np.int64)


def disc_directions(size: int = ID_MAP_SIZE) -> np.ndarray:
    """(size, size, 3) unit directions at the texel centres of the hemisphere map: azimuthal
    equidistant, so every texel spans the same angle (90 degrees / (size / 2)) even near the
    horizon. Texel (i, j) <-> m = (2 (j + 0.5) / size - 1, 2 (i + 0.5) / size - 1),
    theta = |m| * 90 degrees (at most 90), phi = atan2(m_y, m_x)."""
    c = 2 * (np.arange(size) + 0.5) / size - 1
    mx, my = np.meshgrid(c, c)
    r = np.minimum(np.hypot(mx, my), 1.0)
    theta = r * np.pi / 2
    phi = np.arctan2(my, mx)
    return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=-1)


def map_coordinates(d: np.ndarray) -> np.ndarray:
    """(N, 2) position in [-1, 1]^2 of unit directions (z >= 0) on the hemisphere map:
    (x, y) * (2 theta / pi) / sin(theta), continuous at the zenith (limit 2 / pi)."""
    sin_t = np.hypot(d[:, 0], d[:, 1])
    theta = np.arccos(np.clip(d[:, 2], -1, 1))
    scale = np.where(sin_t > 1e-9, (2 * theta / np.pi) / np.maximum(sin_t, 1e-12), 2 / np.pi)
    return d[:, :2] * scale[:, None]


def cell_id_map(vectors: np.ndarray, triangles: np.ndarray, size: int = ID_MAP_SIZE) -> np.ndarray:
    """(size, size) float32: the cell (interpolation_cells order) of each texel's direction on
    the hemisphere map, chosen exactly as the decoder chooses (row i is m_y, bottom row first)."""
    si = SphericalInterpolator(vectors, triangles)
    d = disc_directions(size).reshape(-1, 3)
    m = len(si.triangles)
    out = np.empty(len(d), np.int64)
    for s in range(0, len(d), 4096):
        chunk = d[s:s + 4096]
        bary = np.einsum("tij,nj->nti", si._inverse, chunk)
        score = bary.min(axis=2)
        best = np.argmax(score, axis=1)
        inside = score[np.arange(len(chunk)), best] >= -1e-12
        ids = best.copy()
        if (~inside).any():
            ids[~inside] = m + _nearest_edge(si, chunk[~inside])
        out[s:s + 4096] = ids
    return out.reshape(size, size).astype(np.float32)


def _nearest_edge(si: SphericalInterpolator, d: np.ndarray) -> np.ndarray:
    n = si._edge_normal
    p = d[:, None, :] - np.einsum("ne,ej->nej", d @ n.T, n)
    ab = np.einsum("eij,nej->nei", si._edge_pinv, p)
    on_arc = (ab >= 0).all(axis=2) & (ab.sum(axis=2) > 0)
    cos_arc = np.where(on_arc, np.linalg.norm(p, axis=2), -np.inf)
    cos_end = np.maximum(d @ si.vectors[si.boundary[:, 0]].T, d @ si.vectors[si.boundary[:, 1]].T)
    return np.argmax(np.maximum(cos_arc, cos_end), axis=1)


def shader_weights(rows: np.ndarray, verts: np.ndarray, id_map: np.ndarray, directions: np.ndarray):
    """The shader's arithmetic in numpy: (N, 3) vertex indices and weights for directions (N, 3)
    via the id map (nearest texel) and the cell rows. Used by tests and by the add-on's checks."""
    d = normalize(directions)
    d[:, 2] = np.maximum(d[:, 2], 0.0)
    d = normalize(d)
    size = id_map.shape[0]
    m = map_coordinates(d)
    j = np.clip(np.floor((m[:, 0] + 1) / 2 * size), 0, size - 1).astype(int)
    i = np.clip(np.floor((m[:, 1] + 1) / 2 * size), 0, size - 1).astype(int)
    cell = id_map[i, j].astype(int)
    w = np.clip(np.einsum("nij,nj->ni", rows[cell], d), 0, None)
    w /= np.maximum(w.sum(axis=1, keepdims=True), 1e-20)
    return verts[cell], w


# ----------------------------------------------------------------------------- the atlas


AUTO_WIDTH_MAX = 4096  # width=None tries widths up to this (or the narrowest possible, if wider)
AUTO_WIDTH_STEP = 4  # ... in steps of this many texels (every candidate a multiple of it)
MAX_TEXTURE_SIDE = 16384  # what GPUs commonly take: an auto width avoids a taller atlas where it can


def shelf_pack(shapes, width: int):
    """Rectangles (h, w) placed in order, left to right in rows (shelves) of `width` texels, a
    new row above the tallest of the current one when the next does not fit: (origins (x, y)
    from the bottom-left, height used rounded up to a multiple of 4, at least 4)."""
    x = y = row_h = 0
    origins = []
    for h, w in shapes:
        if w > width:
            raise ValueError(f"a block {w} texels wide does not fit an atlas {width} wide")
        if x + w > width:
            x, y, row_h = 0, y + row_h, 0
        origins.append((x, y))
        x += w
        row_h = max(row_h, h)
    height = y + row_h
    height += (-height) % 4
    return origins, max(height, 4)


def atlas_height(band_shapes, shared_shapes, steps: int, width: int) -> int:
    """Rows of an atlas `width` texels wide: the bands, the shared blocks, 4 rows with the directory."""
    return shelf_pack(band_shapes, width)[1] * steps + shelf_pack(shared_shapes, width)[1] + 4


def choose_width(band_shapes, shared_shapes, steps: int, directory_length: int) -> int:
    """The width that packs the atlas in the fewest texels: every multiple of AUTO_WIDTH_STEP
    from the narrowest possible (the widest block, the directory row) up to AUTO_WIDTH_MAX.
    Among equals, the squarer atlas, then the narrower; a candidate whose longer side would
    pass MAX_TEXTURE_SIDE loses to any that does not."""
    step = AUTO_WIDTH_STEP
    narrowest = max([w for _, w in list(band_shapes) + list(shared_shapes)] + [directory_length, 1])
    lo = -(-narrowest // step) * step
    best = None
    for width in range(lo, max(lo, AUTO_WIDTH_MAX) + 1, step):
        height = atlas_height(band_shapes, shared_shapes, steps, width)
        key = (max(width, height) > MAX_TEXTURE_SIDE, width * height, max(width, height) / min(width, height), width)
        if best is None or key < best[0]:
            best = (key, width)
    return best[1]


def flip_rows(stack_image: np.ndarray) -> np.ndarray:
    """Package images have row 0 at the top; the atlas has row 0 at the bottom."""
    return np.ascontiguousarray(stack_image[::-1])


def build_atlas(manifest, load_factors, components: int, width: int | None = None, id_map_size: int = ID_MAP_SIZE,
                load_warp=None, load_analytic=None):
    """Pack what the shader needs into one atlas image.

    load_factors(step, channel) -> (mean (V, L), singular values (c,), spatial (H, W, c),
    angular (V, L, c)) as stored in the package; `components` is how many the real-time path
    uses (at most the package's); load_warp(interval) -> (H, W, 3) onset, width, changed of the
    interval between steps `interval` and `interval + 1` (format version 2), or None for a
    package without time-warp maps. load_analytic(step) -> (H, W, 12) Principled inputs
    (schema.ANALYTIC_CHANNELS, format version 4), or None for a package without an analytic
    layer. `width`: the atlas's width in texels, or None (the
    default) for the one that packs it in the fewest texels (choose_width). Returns (image
    (H, W, 4) row 0 at the bottom, layout); layout["size"] is [width, height]: readers take
    the atlas's size from there (or from the image), never from a constant.

    Every aging step gets a band of the same shape, stacked bottom-up (band s at
    y = s * band_height), so a shader picks a step by an offset it computes from the age.
    In band coordinates (texels, origin bottom-left):
    - "spatial"[b]: an (H + 2) x (W + 2) block per (channel, block b): texture RGBA = terms
      4b .. 4b + 3 with a one-texel wrapped border (hardware bilinear then tiles). Term 0 is
      the constant 1 (for the mean), term k >= 1 is spatial component k - 1 times its singular
      value. Package texel (row r from the top, column c) sits at (x + 1 + c, y + 1 + H - 1 - r).
    - "angular"[b]: a V x L block per (channel, block b): (view v, light l) at (x + l, y + v),
      RGBA = terms 4b .. 4b + 3: term 0 the mean, term k the angular component k - 1.
    So value = sum over terms of spatial term x angular term, four at a time.
    - "albedo": an (H + 2) x (W + 2) block like a spatial one, RGB = the texel's diffuse albedo
      for world light (the value averaged over views and lights / the lights' mean cosine).
    - "warp": an (H + 2) x (W + 2) block like a spatial one, RGB = onset, width, changed of the
      interval from this step to the next (the package's time-warp maps); where there are none
      (the last step, a version 1 package) the identity ramp (0.5, 1, 0), under which warped
      interpolation is linear interpolation. layout["time_warp"] says whether the maps are real.
    - "analytic"[b], b = 0, 1, 2 (packages with an analytic layer only): (H + 2) x (W + 2)
      blocks like a spatial one, RGBA = the step's map channels 4b .. 4b + 3 (Base Color and
      Metallic; Roughness, Specular IOR Level, Anisotropic, Anisotropic Rotation; Coat Weight,
      Coat Roughness). Read bilinearly at uv, as the decoder reads the maps. The directory
      does not list them: the node group renders the layer on both paths (on the OSL path
      through its Layer output, beside the Script node's residual).
    Shared (outside the bands, above them): "cells_views" / "cells_lights": 4 x n blocks
    (column k = weight row k, column 3 = vertex indices, cell n at y + n); "ids_views" /
    "ids_lights": the cell-id maps (size x size, bottom row = y of -1 on the disc).
    The top row is the directory (layout_directory): the layout as numbers, so a generic
    shader (the OSL one) reads everything it needs from the image itself.
    Blocks go in that order into rows (shelf_pack): a band's blocks per channel and block,
    spatial then angular, then albedo and warp; the shared ones cells then ids, views first.
    """
    m = manifest
    H, W = m.height, m.width
    V, L = len(m.views), len(m.lights)
    terms = components + 1
    blocks = (terms + 3) // 4
    steps = len(m.steps)
    layout = {"components": components, "terms": terms, "blocks": blocks, "resolution": [W, H],
              "views": V, "lights": L, "id_map_size": id_map_size, "steps": steps,
              "ages": [float(st.age) for st in m.steps], "channels": 3, "time_warp": False}
    # diffuse albedo for the world light: the value averaged over all views and lights,
    # divided by the average cosine of the lights (a Lambertian of albedo a gives a exactly)
    mean_cos = float(np.mean(np.clip(m.lights.vectors[:, 2], 0.0, None)))
    normal_map = False
    band_items = []  # per step: [(key, block)], key = ("spatial", ch, b) / ("angular", ch, b) / ("albedo",) / ("warp",)
    for s in range(steps):
        items = []
        albedo = np.ones((H, W, 4), np.float32)
        for ch in range(3):
            mean, sv, spatial, angular = load_factors(s, ch)
            c = min(components, len(sv))
            sp = np.zeros((H, W, blocks * 4), np.float32)
            sp[:, :, 0] = 1.0
            sp[:, :, 1:1 + c] = spatial[:, :, :c] * sv[:c]
            an = np.zeros((V, L, blocks * 4), np.float32)
            an[:, :, 0] = mean
            an[:, :, 1:1 + c] = angular[:, :, :c]
            albedo[:, :, ch] = np.maximum(sp @ (an.mean(axis=(0, 1)) / mean_cos), 0.0)
            for b in range(blocks):
                tex = flip_rows(sp[:, :, 4 * b:4 * b + 4])
                items.append((("spatial", ch, b), np.pad(tex, ((1, 1), (1, 1), (0, 0)), mode="wrap")))
                items.append((("angular", ch, b), an[:, :, 4 * b:4 * b + 4]))
        items.append((("albedo",), np.pad(flip_rows(albedo), ((1, 1), (1, 1), (0, 0)), mode="wrap")))
        maps = load_warp(s) if load_warp is not None and s < steps - 1 else None
        warp = np.empty((H, W, 4), np.float32)
        warp[...] = IDENTITY_WARP
        if maps is not None:
            warp[:, :, :3] = maps
            layout["time_warp"] = True
        items.append((("warp",), np.pad(flip_rows(warp), ((1, 1), (1, 1), (0, 0)), mode="wrap")))
        if load_analytic is not None:
            maps = np.asarray(load_analytic(s), np.float32)
            normal_map = normal_map or has_normal_map(maps)
            for b in range(3):
                tex = flip_rows(maps[:, :, 4 * b:4 * b + 4])
                items.append((("analytic", b), np.pad(tex, ((1, 1), (1, 1), (0, 0)), mode="wrap")))
        band_items.append(items)
    band_shapes = [blk.shape[:2] for _, blk in band_items[0]]
    if any([blk.shape[:2] for _, blk in items] != band_shapes for items in band_items):
        raise ValueError("every step must have the same layout")
    shared_items = []
    for key, dset in (("views", m.views), ("lights", m.lights)):
        rows, verts = interpolation_cells(dset.vectors, dset.triangles)
        table = np.zeros((len(rows), 4, 4), np.float32)
        table[:, :3, :3] = rows
        table[:, 3, :3] = verts
        shared_items.append((f"cells_{key}", table))
        ids = cell_id_map(dset.vectors, dset.triangles, id_map_size)
        shared_items.append((f"ids_{key}", np.repeat(ids[:, :, None], 4, axis=2)))
    shared_shapes = [blk.shape[:2] for _, blk in shared_items]
    directory_length = 5 + 3 * blocks + steps + 2  # layout_directory's rows
    if width is None:
        width = choose_width(band_shapes, shared_shapes, steps, directory_length)
    elif directory_length > width:
        raise ValueError(f"{steps} steps and {blocks} blocks do not fit the atlas directory")
    band_origins, band_h = shelf_pack(band_shapes, width)
    shared_origins, shared_h = shelf_pack(shared_shapes, width)
    entries = {"spatial": [[None] * blocks for _ in range(3)], "angular": [[None] * blocks for _ in range(3)]}
    if load_analytic is not None:
        entries["analytic"] = [None] * 3
        # which model the node group builds per step (schema.ANALYTIC_MODELS), and whether with
        # a normal map (a step's normals not all the surface's)
        layout["analytic_model"] = manifest.analytic_model
        layout["analytic_normal_map"] = normal_map
    for (key, _), pos in zip(band_items[0], band_origins):
        if len(key) == 3:
            entries[key[0]][key[1]][key[2]] = pos
        elif len(key) == 2:
            entries[key[0]][key[1]] = pos
        else:
            entries[key[0]] = pos
    layout.update(entries)
    layout["band_height"] = band_h
    shared_y = band_h * steps
    for (key, _), (x, y) in zip(shared_items, shared_origins):
        layout[key] = (x, y + shared_y)
    directory = layout_directory(layout)
    assert len(directory) == directory_length
    rows = shared_y + shared_h
    image = np.zeros((rows + 4, width, 4), np.float32)
    for s, items in enumerate(band_items):
        for (_, blk), (x, y) in zip(items, band_origins):
            image[s * band_h + y:s * band_h + y + blk.shape[0], x:x + blk.shape[1]] = blk
    for (_, blk), (x, y) in zip(shared_items, shared_origins):
        image[shared_y + y:shared_y + y + blk.shape[0], x:x + blk.shape[1]] = blk
    image[-1, :len(directory)] = directory
    layout["size"] = [image.shape[1], image.shape[0]]
    return image, layout


DIRECTORY_MAGIC = 7301.0  # first value of the directory row: "this is a TV-BTF atlas"
DIRECTORY_VERSION = 2  # 2 adds the time-warp blocks
IDENTITY_WARP = (0.5, 1.0, 0.0, 1.0)  # onset, width, changed (, alpha): ramp_weight(t) = t
MODES = ("linear", "warped")


def layout_directory(layout: dict) -> np.ndarray:
    """(n, 4) float32 texels of the atlas's top row, read by the OSL shader:
    0: (magic, 1 = directory version, steps, terms)   1: (blocks, id map size, W, H)
    2: (views, lights, band height, 0)                3: (cells_views x, y, cells_lights x, y)
    4: (ids_views x, y, ids_lights x, y)
    5 + ch * blocks + b: (spatial x, y, angular x, y) of channel ch, block b
    5 + 3 * blocks + s: (age of step s, 0, 0, 0)
    5 + 3 * blocks + steps: (albedo x, y, 0, 0)
    6 + 3 * blocks + steps: (warp x, y, 1 if the package's time-warp maps are in it else 0, 0)."""
    blocks = layout["blocks"]
    rows = [(DIRECTORY_MAGIC, DIRECTORY_VERSION, layout["steps"], layout["terms"]),
            (blocks, layout["id_map_size"], *layout["resolution"]),
            (layout["views"], layout["lights"], layout["band_height"], 0),
            (*layout["cells_views"], *layout["cells_lights"]),
            (*layout["ids_views"], *layout["ids_lights"])]
    for ch in range(3):
        for b in range(blocks):
            rows.append((*layout["spatial"][ch][b], *layout["angular"][ch][b]))
    rows += [(age, 0, 0, 0) for age in layout["ages"]]
    rows.append((*layout["albedo"], 0, 0))
    rows.append((*layout["warp"], float(layout["time_warp"]), 0))
    return np.asarray(rows, np.float32)


def read_directory(image: np.ndarray) -> dict:
    """The layout back from an atlas's top row (what the OSL shader reads), for checks."""
    row = image[-1]
    if row[0, 0] != DIRECTORY_MAGIC:
        raise ValueError("not a TV-BTF atlas: no directory in the top row")
    if row[0, 1] != DIRECTORY_VERSION:
        raise ValueError(f"atlas directory version {row[0, 1]:g}, this reader knows {DIRECTORY_VERSION}")
    steps, terms = int(row[0, 2]), int(row[0, 3])
    blocks, size, W, H = (int(x) for x in row[1])
    out = {"steps": steps, "terms": terms, "blocks": blocks, "id_map_size": size, "resolution": [W, H],
           "views": int(row[2, 0]), "lights": int(row[2, 1]), "band_height": int(row[2, 2]),
           "cells_views": [int(row[3, 0]), int(row[3, 1])], "cells_lights": [int(row[3, 2]), int(row[3, 3])],
           "ids_views": [int(row[4, 0]), int(row[4, 1])], "ids_lights": [int(row[4, 2]), int(row[4, 3])]}
    out["spatial"] = [[[int(row[5 + ch * blocks + b, 0]), int(row[5 + ch * blocks + b, 1])] for b in range(blocks)]
                      for ch in range(3)]
    out["angular"] = [[[int(row[5 + ch * blocks + b, 2]), int(row[5 + ch * blocks + b, 3])] for b in range(blocks)]
                      for ch in range(3)]
    out["ages"] = [float(row[5 + 3 * blocks + s, 0]) for s in range(steps)]
    out["albedo"] = [int(row[5 + 3 * blocks + steps, 0]), int(row[5 + 3 * blocks + steps, 1])]
    out["warp"] = [int(row[6 + 3 * blocks + steps, 0]), int(row[6 + 3 * blocks + steps, 1])]
    out["time_warp"] = bool(row[6 + 3 * blocks + steps, 2])
    return out


def _fetch(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Nearest texel at texel coordinates (x, y) (origin bottom-left): what a Closest lookup reads."""
    return image[np.clip(np.floor(y).astype(int), 0, image.shape[0] - 1),
                 np.clip(np.floor(x).astype(int), 0, image.shape[1] - 1)]


def _bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear at texel coordinates (texel centres at +0.5): what a Linear lookup reads."""
    x0 = np.floor(x - 0.5)
    y0 = np.floor(y - 0.5)
    fx, fy = (x - 0.5 - x0)[:, None], (y - 0.5 - y0)[:, None]
    x0, y0 = x0.astype(int), y0.astype(int)
    def at(dx, dy):
        return image[np.clip(y0 + dy, 0, image.shape[0] - 1), np.clip(x0 + dx, 0, image.shape[1] - 1)]
    return (1 - fx) * (1 - fy) * at(0, 0) + fx * (1 - fy) * at(1, 0) + (1 - fx) * fy * at(0, 1) + fx * fy * at(1, 1)


def _cell_weights(image, layout, key, d):
    """Vertex indices (N, 3) and weights (N, 3): the id-map lookup, then the cell's rows."""
    size = layout["id_map_size"]
    ix, iy = layout[f"ids_{key}"]
    cx, cy = layout[f"cells_{key}"]
    mc = map_coordinates(d)
    cell = _fetch(image, ix + (mc[:, 0] + 1) / 2 * size, iy + (mc[:, 1] + 1) / 2 * size)[:, 0]
    rows = [_fetch(image, np.full(len(d), cx + k + 0.5), cy + cell + 0.5)[:, :3] for k in range(4)]
    w = np.clip(np.stack([np.sum(rows[k] * d, axis=1) for k in range(3)], 1), 0, None)
    w /= np.maximum(w.sum(axis=1, keepdims=True), 1e-20)
    return np.rint(rows[3]).astype(int), w


def _block_bilinear(image, layout, key, uv, band_y):
    """A spatial-like block ((H + 2) x (W + 2), wrapped border) sampled bilinearly at uv."""
    W, H = layout["resolution"]
    x0, y0 = layout[key]
    return _bilinear(image, x0 + 1 + np.mod(uv[:, 0], 1) * W, band_y + y0 + 1 + np.mod(uv[:, 1], 1) * H)


def atlas_step_weights(image: np.ndarray, layout: dict, uv: np.ndarray, age: np.ndarray, mode: str = "linear",
                       sharpness: float = 1.0):
    """(i0 (N,), t (N,)): the earlier step and the weight of the next one, as the shaders compute
    them: linear in age, or warped by the interval's maps (bilinear at uv) through ramp_weight."""
    if mode not in MODES:
        raise ValueError(f"interpolation {mode!r} is not one of {', '.join(MODES)}")
    n = len(uv)
    ages = np.asarray(layout["ages"])
    a = np.clip(np.broadcast_to(np.asarray(age, np.float64).reshape(-1), (n,)), ages[0], ages[-1])
    if len(ages) == 1:
        return np.zeros(n, int), np.zeros(n)
    i0 = np.clip(np.searchsorted(ages, a, side="right") - 1, 0, len(ages) - 2)
    t = np.clip((a - ages[i0]) / np.maximum(ages[i0 + 1] - ages[i0], 1e-12), 0, 1)
    if mode == "warped":
        maps = _block_bilinear(image, layout, "warp", uv, i0 * layout["band_height"])
        t = ramp_weight(t, maps[:, 0], maps[:, 1], maps[:, 2], sharpness)
    return i0, t


def atlas_albedo(image: np.ndarray, layout: dict, uv: np.ndarray, age: np.ndarray, mode: str = "linear",
                 sharpness: float = 1.0) -> np.ndarray:
    """(N, 3) world-light albedo the shaders read (bilinear, blended between steps like values)."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    i0, t = atlas_step_weights(image, layout, uv, age, mode, sharpness)
    out = np.zeros((len(uv), 3))
    for off, weight in ((0, 1 - t), (1, t)):
        s = np.minimum(i0 + off, layout["steps"] - 1)
        out += weight[:, None] * _block_bilinear(image, layout, "albedo", uv, s * layout["band_height"])[:, :3]
    return out


def atlas_decode(image: np.ndarray, layout: dict, uv: np.ndarray, view: np.ndarray, light: np.ndarray,
                 age: np.ndarray, mode: str = "linear", sharpness: float = 1.0) -> np.ndarray:
    """The shaders' arithmetic replayed in numpy on the atlas: (N, 3) RGB for N queries.

    uv (N, 2) (wrapping), unit view / light (N, 3) in the tangent frame, age (N,), the
    interpolation between steps `linear` or `warped` (with its sharpness). The node group and
    the OSL shader compute exactly this; tests hold it to tvbtf.package.decode."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    n = len(uv)
    def unit(d):
        d = np.broadcast_to(np.asarray(d, np.float64).reshape(-1, 3), (n, 3)).copy()
        d[:, 2] = np.maximum(d[:, 2], 0.0)
        return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-20)
    view, light = unit(view), unit(light)
    ages = np.asarray(layout["ages"])
    i0, t = atlas_step_weights(image, layout, uv, age, mode, sharpness)
    vi, vw = _cell_weights(image, layout, "views", view)
    li, lw = _cell_weights(image, layout, "lights", light)
    W, H = layout["resolution"]
    u = np.mod(uv[:, 0], 1.0)
    v = np.mod(uv[:, 1], 1.0)
    out = np.zeros((n, 3))
    for step_offset, weight in ((0, 1 - t), (1, t)):
        s = np.minimum(i0 + step_offset, len(ages) - 1)
        band_y = s * layout["band_height"]
        for ch in range(3):
            value = np.zeros(n)
            for b in range(layout["blocks"]):
                sx, sy = layout["spatial"][ch][b]
                spatial = _bilinear(image, sx + 1 + u * W, band_y + sy + 1 + v * H)
                ax, ay = layout["angular"][ch][b]
                ang = np.zeros((n, 4))
                for i in range(3):
                    for j in range(3):
                        tap = _fetch(image, ax + li[:, j] + 0.5, band_y + ay + vi[:, i] + 0.5)
                        ang += (vw[:, i] * lw[:, j])[:, None] * tap
                value += np.sum(spatial * ang, axis=1)
            out[:, ch] += weight * value
    return out.astype(np.float32)
