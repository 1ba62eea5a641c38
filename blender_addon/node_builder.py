"""The node group that evaluates a package for the scene's lights, in Cycles and EEVEE.

It computes exactly what tvbtf.format.render_tables.atlas_decode computes (the reference
decoder's interpolation, via the atlas): per light slot, the light direction and distance
from two helper Empties (light_rig.py), the view and light directions in the tangent frame
(normal + UV tangent, normalised), the cell lookups and barycentric weights, the 3 x 3
angular taps and the spatial terms of the two aging steps around Age, and the radiance
value * E / pi with E the light's irradiance at normal incidence.

Structure, and why:
- The sum over terms for one colour channel is a node group of its own ("... R/G/B"),
  instanced per light and aging step: building a node tree from Python slows down with its
  size (every new link updates the tree), so many small trees build in linear time.
- Each (light, channel, step) product feeds its own Emission closure, all summed with Add
  Shader: Cycles compiles each closure's inputs separately, so its SVM stack (a few hundred
  floats; "out of SVM stack space" renders black) holds one partial sum at a time,
  however many lights and components there are.
"""

from __future__ import annotations

import math
import os

import bpy

from .tvbtf_format.schema import ANALYTIC_MODEL, SCHLICK_COAT_F0, SCHLICK_COAT_MODEL

GROUP_PREFIX = "TV-BTF "


class Graph:
    """Small helpers that add and link nodes inside one node tree."""

    def __init__(self, tree):
        self.tree = tree
        self.nodes = tree.nodes
        self.links = tree.links
        self.count = 0
        self.lookups = 0

    def node(self, kind, **props):
        n = self.nodes.new(kind)
        for k, v in props.items():
            setattr(n, k, v)
        n.location = (200 * (self.count // 60), -40 * (self.count % 60))
        self.count += 1
        return n

    def link(self, out, inp):
        self.links.new(out, inp)

    def value(self, v):
        n = self.node("ShaderNodeValue")
        n.outputs[0].default_value = v
        return n.outputs[0]

    def math(self, op, a, b=None, c=None, clamp=False):
        n = self.node("ShaderNodeMath", operation=op, use_clamp=clamp)
        for i, x in enumerate((a, b, c)):
            if x is None:
                continue
            if isinstance(x, (int, float)):
                n.inputs[i].default_value = float(x)
            else:
                self.link(x, n.inputs[i])
        return n.outputs[0]

    def vmath(self, op, a, b=None, c=None, out="Vector"):
        n = self.node("ShaderNodeVectorMath", operation=op)
        for i, x in enumerate((a, b, c)):
            if x is None:
                continue
            if isinstance(x, (tuple, list)):
                n.inputs[i].default_value = x
            else:
                self.link(x, n.inputs[i])
        return n.outputs[out] if out == "Value" else n.outputs[0]

    def combine(self, x, y, z=0.0):
        n = self.node("ShaderNodeCombineXYZ")
        for i, v in enumerate((x, y, z)):
            if isinstance(v, (int, float)):
                n.inputs[i].default_value = float(v)
            else:
                self.link(v, n.inputs[i])
        return n.outputs[0]

    def separate(self, vec):
        n = self.node("ShaderNodeSeparateXYZ")
        self.link(vec, n.inputs[0])
        return n.outputs[0], n.outputs[1], n.outputs[2]

    def dot(self, a, b):
        return self.vmath("DOT_PRODUCT", a, b, out="Value")

    def normalize(self, v):
        return self.vmath("NORMALIZE", v)

    def lookup(self, image, x, y, size, linear=False):
        """(colour socket, alpha socket) of the atlas at texel coordinates (x, y) from the bottom-left."""
        w, h = size
        uv = self.combine(self.math("DIVIDE", x, float(w)), self.math("DIVIDE", y, float(h)))
        tex = self.node("ShaderNodeTexImage", image=image, interpolation="Linear" if linear else "Closest",
                        extension="EXTEND")
        self.link(uv, tex.inputs[0])
        self.lookups += 1
        return tex.outputs["Color"], tex.outputs["Alpha"]


def _new_tree(name: str):
    """A new shader node tree; Blender makes the name unique. Never replaces a tree by name:
    another material's group may carry it."""
    return bpy.data.node_groups.new(name, "ShaderNodeTree")


def parts_of(group) -> list | None:
    """The per-channel part trees a group instances ([channel][chunk], then on a layered
    package the picked parts of the three channels: channel_group), from its pointers."""
    parts = group.get("tvbtf_parts")
    if parts is None:
        return None
    channels = [int(k.split(":")[0]) for k in parts.keys()]
    out = [[] for _ in range(max(channels, default=2) + 1)]
    for key in sorted(parts.keys(), key=lambda k: (int(k.split(":")[0]), int(k.split(":")[1]))):
        ch, _ = map(int, key.split(":"))
        tree = parts[key]
        if tree is None:
            return None
        out[ch].append(tree)
    return out


def remove_group(group, keep=None):
    """Delete a group and the part trees it owns (except those in `keep`)."""
    kept = {t for ps in (keep or []) for t in ps}
    for ps in parts_of(group) or []:
        for tree in ps:
            if tree not in kept and tree.name in bpy.data.node_groups:
                bpy.data.node_groups.remove(tree)
    bpy.data.node_groups.remove(group)


BLOCKS_PER_CLOSURE = 2  # 8 terms per closure: what Cycles' SVM stack holds with room to spare


def channel_group(name: str, image, layout: dict, ch: int, blocks: range, picked: bool = False):
    """Node group: channel `ch`'s sum over the terms of `blocks` (four terms each) of spatial
    x angular, for one aging step (its band's y offset) and one (view, light) pair given as
    cells and weights. picked: the angular factors at the first view cell and the first light
    cell alone (weights ignored), one lookup per block where the interpolation takes nine: the
    caller puts there the vertex each sample picks with its barycentric weight (Dither)."""
    tree = _new_tree(name)
    iface = tree.interface
    for sock in ("View Cells", "View Weights", "Light Cells", "Light Weights"):
        iface.new_socket(sock, in_out="INPUT", socket_type="NodeSocketVector")
    for sock in ("U", "V", "Band Y", "Detail"):
        iface.new_socket(sock, in_out="INPUT", socket_type="NodeSocketFloat")
    iface.new_socket("Value", in_out="OUTPUT", socket_type="NodeSocketFloat")
    g = Graph(tree)
    gin = g.node("NodeGroupInput")
    gout = g.node("NodeGroupOutput")
    vi, vw = g.separate(gin.outputs["View Cells"]), g.separate(gin.outputs["View Weights"])
    li, lw = g.separate(gin.outputs["Light Cells"]), g.separate(gin.outputs["Light Weights"])
    u, v, band_y, detail = (gin.outputs[k] for k in ("U", "V", "Band Y", "Detail"))
    atlas = layout["size"]
    W, H = layout["resolution"]
    wij = [] if picked else [[g.math("MULTIPLY", vw[i], lw[j]) for j in range(3)] for i in range(3)]
    # The angular rows depend on the view and step only, so Cycles would merge them across
    # lights (identical nodes) and keep them alive on its SVM stack from the first light's
    # closures to the last light's. A term of 1e-20 x the light's cell, which changes no
    # float32 value, keeps them per light.
    rows = [g.math("ADD", g.math("MULTIPLY_ADD", li[0], 1e-20, vi[i]), band_y) for i in range(1 if picked else 3)]
    # the same for the spatial lookups, which depend on uv and the step alone: merged across
    # lights, their terms (3 channels x 2 steps x 4 per block) filled the stack at 4 lights x 16 components
    per_light_band_y = g.math("MULTIPLY_ADD", li[0], 1e-20, band_y)
    value = None
    for b in blocks:
        ax, ay = layout["angular"][ch][b]
        acc_c = acc_a = None
        if picked:
            acc_c, acc_a = g.lookup(image, g.math("ADD", li[0], ax + 0.5), g.math("ADD", rows[0], ay + 0.5), atlas)
        for i in range(0 if picked else 3):
            y = g.math("ADD", rows[i], ay + 0.5)
            for j in range(3):
                col, alpha = g.lookup(image, g.math("ADD", li[j], ax + 0.5), y, atlas)
                c_term = g.vmath("SCALE", col, None)
                g.link(wij[i][j], c_term.node.inputs["Scale"])
                a_term = g.math("MULTIPLY", alpha, wij[i][j])
                acc_c = c_term if acc_c is None else g.vmath("ADD", acc_c, c_term)
                acc_a = a_term if acc_a is None else g.math("ADD", acc_a, a_term)
        sx, sy = layout["spatial"][ch][b]
        x = g.math("MULTIPLY_ADD", u, float(W), sx + 1.0)
        y = g.math("ADD", g.math("MULTIPLY_ADD", v, float(H), sy + 1.0), per_light_band_y)
        col, alpha = g.lookup(image, x, y, atlas, linear=True)
        terms = list(g.separate(col)) + [alpha]
        for j in range(4):
            k = 4 * b + j  # term k (component k - 1) counts min(1, max(0, Detail - k + 1))
            if k > 0:
                weight = g.math("MINIMUM", g.math("MAXIMUM", g.math("SUBTRACT", detail, k - 1), 0.0), 1.0)
                terms[j] = g.math("MULTIPLY", terms[j], weight)
        dotted = g.math("ADD", g.dot(acc_c, g.combine(*terms[:3])), g.math("MULTIPLY", acc_a, terms[3]))
        value = dotted if value is None else g.math("ADD", value, dotted)
    g.link(value, gout.inputs["Value"])
    tree["tvbtf_lookups"] = g.lookups
    return tree


def _select(g: Graph, values, index):
    """Piecewise-constant choice values[index] for a float index (0, 1, 2, ...), in math nodes."""
    out = g.value(float(values[0]))
    for k in range(1, len(values)):
        step = g.math("GREATER_THAN", index, k - 0.5)
        out = g.math("MULTIPLY_ADD", step, float(values[k] - values[k - 1]), out)
    return out


def _to_tangent(g: Graph, vec, T, B, N):
    x, y, z = g.dot(vec, T), g.dot(vec, B), g.dot(vec, N)
    z = g.math("MAXIMUM", z, 0.0)
    return g.normalize(g.combine(x, y, z)), z


def _map_coordinates(g: Graph, d):
    """Azimuthal-equidistant map position of a unit direction (render_tables.map_coordinates)."""
    x, y, z = g.separate(d)
    sin_t = g.math("MAXIMUM", g.math("SQRT", g.math("ADD", g.math("MULTIPLY", x, x), g.math("MULTIPLY", y, y))), 1e-9)
    theta = g.math("ARCCOSINE", g.math("MINIMUM", z, 1.0))
    scale = g.math("DIVIDE", g.math("MULTIPLY", theta, 2.0 / math.pi), sin_t)
    return g.math("MULTIPLY", x, scale), g.math("MULTIPLY", y, scale)


def _cell_weights(g: Graph, image, layout, key, d):
    """Vertex indices (3 float sockets) and weights (3 sockets) for a tangent-frame direction."""
    size = layout["id_map_size"]
    ix, iy = layout[f"ids_{key}"]
    cx, cy = layout[f"cells_{key}"]
    atlas = layout["size"]
    mx, my = _map_coordinates(g, d)
    px = g.math("ADD", g.math("MULTIPLY", g.math("ADD", mx, 1.0), size / 2), float(ix))
    py = g.math("ADD", g.math("MULTIPLY", g.math("ADD", my, 1.0), size / 2), float(iy))
    cell, _ = g.lookup(image, px, py, atlas)
    cell_id, _, _ = g.separate(cell)
    y = g.math("ADD", cell_id, cy + 0.5)
    rows = [g.lookup(image, cx + k + 0.5, y, atlas)[0] for k in range(4)]
    w = [g.math("MAXIMUM", g.dot(rows[k], d), 0.0) for k in range(3)]
    total = g.math("MAXIMUM", g.math("ADD", g.math("ADD", w[0], w[1]), w[2]), 1e-20)
    weights = [g.math("DIVIDE", wk, total) for wk in w]
    return list(g.separate(rows[3])), weights


def _warp_weight(g: Graph, image, layout, u, v, band_y, t, warped, sharpness):
    """The later step's weight: t, or under warped interpolation the interval's per-texel ramp
    (format.interp.ramp_weight of the warp block read bilinearly at uv), mixed by Warped."""
    W, H = layout["resolution"]
    wx, wy = layout["warp"]
    x = g.math("MULTIPLY_ADD", u, float(W), wx + 1.0)
    y = g.math("ADD", g.math("MULTIPLY_ADD", v, float(H), wy + 1.0), band_y)
    col, _ = g.lookup(image, x, y, layout["size"], linear=True)
    onset, width, changed = g.separate(col)
    sharpness = g.math("MAXIMUM", sharpness, 1e-3)  # the decoder refuses <= 0; a linked input may send it
    width = g.math("DIVIDE", width, g.math("MULTIPLY_ADD", changed, g.math("SUBTRACT", sharpness, 1.0), 1.0))
    lo = g.math("MAXIMUM", g.math("MULTIPLY_ADD", width, -0.5, onset), 0.0)
    hi = g.math("MINIMUM", g.math("MULTIPLY_ADD", width, 0.5, onset), 1.0)
    ramp = g.math("DIVIDE", g.math("SUBTRACT", t, lo), g.math("MAXIMUM", g.math("SUBTRACT", hi, lo), 1e-9), clamp=True)
    return g.math("MULTIPLY_ADD", warped, g.math("SUBTRACT", ramp, t), t)


def _principled(g: Graph, T, N, inputs: dict, constants=(), coat_normal=None):
    """A Principled BSDF in the configuration the layer is fitted in (docs/principled.md): N its
    Normal, coat_normal its Coat Normal (default N)."""
    bsdf = g.node("ShaderNodeBsdfPrincipled", distribution="GGX")
    for socket, value in (("IOR", 1.5), ("Coat IOR", 1.5), ("Diffuse Roughness", 0.0), ("Alpha", 1.0),
                          ("Subsurface Weight", 0.0), ("Transmission Weight", 0.0), ("Sheen Weight", 0.0),
                          ("Emission Strength", 0.0), ("Thin Film Thickness", 0.0), ("Coat Weight", 0.0),
                          *constants):
        bsdf.inputs[socket].default_value = value
    for socket in ("Specular Tint", "Coat Tint"):
        bsdf.inputs[socket].default_value = (1.0, 1.0, 1.0, 1.0)
    coat_normal = N if coat_normal is None else coat_normal
    for socket, src in (*inputs.items(), ("Tangent", T), ("Normal", N), ("Coat Normal", coat_normal)):
        g.link(src, bsdf.inputs[socket])
    return bsdf.outputs[0]


def _mapped_normal(g: Graph, T, N, normal_x, normal_y):
    """The normal map's normal in world space: (2 x - 1) T + (2 y - 1) B + n_z N, B = N x T, n_z
    the rest of a unit vector (schema.normal_from_channels; past the unit circle n_z is 0 and
    the normalisation scales x and y onto it)."""
    nx = g.math("MULTIPLY_ADD", normal_x, 2.0, -1.0)
    ny = g.math("MULTIPLY_ADD", normal_y, 2.0, -1.0)
    rest = g.math("SUBTRACT", 1.0, g.math("ADD", g.math("MULTIPLY", nx, nx), g.math("MULTIPLY", ny, ny)))
    nz = g.math("SQRT", g.math("MAXIMUM", rest, 0.0))
    B = g.vmath("CROSS_PRODUCT", N, T)
    tilted = g.vmath("MULTIPLY_ADD", T, g.combine(nx, nx, nx), g.vmath("MULTIPLY", N, g.combine(nz, nz, nz)))
    return g.normalize(g.vmath("MULTIPLY_ADD", B, g.combine(ny, ny, ny), tilted))


def _schlick_lobe(g: Graph, T, N, roughness):
    """The Schlick coat's lobe: a Metallic BSDF (GGX, F82 tint) of Base Color 0.04 and white Edge
    Tint, whose F82-tint Fresnel is then Schlick's of F0 0.04. Cycles sets it up as the
    Principled BSDF's metal lobe (the same F82-tint closure), and it is one closure where a
    second Principled BSDF is a node of every lobe."""
    lobe = g.node("ShaderNodeBsdfMetallic", distribution="GGX", fresnel_type="F82")
    lobe.inputs["Base Color"].default_value = (SCHLICK_COAT_F0, SCHLICK_COAT_F0, SCHLICK_COAT_F0, 1.0)
    lobe.inputs["Edge Tint"].default_value = (1.0, 1.0, 1.0, 1.0)
    lobe.inputs["Anisotropy"].default_value = 0.0
    lobe.inputs["Thin Film Thickness"].default_value = 0.0
    for socket, src in (("Roughness", roughness), ("Tangent", T), ("Normal", N)):
        g.link(src, lobe.inputs[socket])
    return lobe.outputs[0]


def _scaled(g: Graph, shader, scale):
    """shader x scale (in [0, 1]): a Mix Shader whose second input is left empty."""
    mix = g.node("ShaderNodeMixShader")
    g.link(g.math("SUBTRACT", 1.0, scale), mix.inputs[0])
    g.link(shader, mix.inputs[1])
    return mix.outputs[0]


def _either(g: Graph, on, a, b):
    """a where on is 0, b where it is 1, exactly (on is 0 or 1)."""
    return g.math("ADD", g.math("MULTIPLY", a, g.math("SUBTRACT", 1.0, on)), g.math("MULTIPLY", b, on))


def _dithered_texel(g: Graph, p, r, on):
    """Texel coordinate p (texel k spans [k, k + 1)) moved, where on is 1, to the centre of one
    of the two texels around it, the further one with its bilinear weight (the random r in
    [0, 1) below it); a Linear lookup there reads that texel's value alone."""
    q = g.math("SUBTRACT", p, 0.5)
    below = g.math("FLOOR", q)
    pick = g.math("ADD", below, g.math("LESS_THAN", r, g.math("SUBTRACT", q, below)))
    return _either(g, on, p, g.math("ADD", pick, 0.5))


def _vertex_pick(g: Graph, cells, weights, r):
    """The cell of one of three interpolation vertices, vertex k with its weight (the random
    r in [0, 1)), as a vector of that cell thrice (what a picked channel_group reads)."""
    past_first = g.math("GREATER_THAN", r, weights[0])
    past_second = g.math("GREATER_THAN", r, g.math("ADD", weights[0], weights[1]))
    cell = g.math("MULTIPLY_ADD", past_first, g.math("SUBTRACT", cells[1], cells[0]), cells[0])
    cell = g.math("MULTIPLY_ADD", past_second, g.math("SUBTRACT", cells[2], cells[1]), cell)
    return g.combine(cell, cell, cell)


def _step_pick(g: Graph, later, r, t_linear):
    """1 with probability `later` (the later step's weight), else 0, from the random r in [0, 1):
    a sample's choice of step. Written so that at a measured age with Age a constant (t_linear 0
    or 1, and `later` with it) Cycles folds it to that constant, as it folds the weight itself."""
    pick = g.math("MULTIPLY", g.math("LESS_THAN", r, later), g.math("GREATER_THAN", t_linear, 0.0))
    return g.math("SUBTRACT", 1.0, g.math("MULTIPLY", g.math("SUBTRACT", 1.0, pick), g.math("LESS_THAN", t_linear, 1.0)))


def _principled_layer(g: Graph, image, layout: dict, u, v, band_y, T, N, cos_view, r_u, r_v, on):
    """The analytic layer (format version 4): per step a Principled BSDF (GGX, reflection only,
    docs/principled.md) of the inputs read from the step's analytic blocks; the two steps'
    shaders (the caller mixes them by the later one's weight); the decoder's tvbtf.shading.layer.

    Between texel centres, Dither on (the default; `on` 1) has each sample read one of the four
    texels around uv, picked at random with its bilinear weight (r_u, r_v: a White Noise of the
    shading position, and every sample of a pixel meets the surface at another point), so the
    samples average the texels' BSDFs: the decoder's layer_blend "bsdfs", which is what the
    simulator's material is between its texel centres. Dither off reads the inputs bilinearly,
    blended: smooth at one sample, but half-way between bare steel and rust Metallic 0.5 and the
    average colour are a lighter BSDF than either (decoder layer_blend "inputs").

    The Schlick-coat model (SCHLICK_COAT_MODEL) has the BSDF's coat off, dims it by
    1 - w F(cos_view) and adds w times a Metallic BSDF of Base Color 0.04 and white Edge Tint
    (its F82-tint Fresnel is then Schlick's, _schlick_lobe), w = Coat Weight."""
    W, H = layout["resolution"]
    schlick = layout.get("analytic_model", ANALYTIC_MODEL) == SCHLICK_COAT_MODEL
    if schlick:  # F(cos view) = 0.04 + 0.96 (1 - cos)^5
        fresnel = g.math("MULTIPLY_ADD", g.math("POWER", g.math("SUBTRACT", 1.0, cos_view, clamp=True), 5.0),
                         1.0 - SCHLICK_COAT_F0, SCHLICK_COAT_F0)
    tu = _dithered_texel(g, g.math("MULTIPLY", u, float(W)), r_u, on)
    tv = _dithered_texel(g, g.math("MULTIPLY", v, float(H)), r_v, on)
    bsdfs = []
    for k_step in range(2):
        texels = []
        for b in range(3):
            ax, ay = layout["analytic"][b]
            x = g.math("ADD", tu, ax + 1.0)
            y = g.math("ADD", g.math("ADD", tv, ay + 1.0), band_y[k_step])
            texels.append(g.lookup(image, x, y, layout["size"], linear=True))
        (base, metallic), (rest, rotation), (coat, normal_y) = texels
        roughness, level, anisotropic = g.separate(rest)
        coat_weight, coat_roughness, normal_x = g.separate(coat)
        # the normal map (when the package has one) tilts the layers below the coat
        shading = _mapped_normal(g, T, N, normal_x, normal_y) if layout.get("analytic_normal_map") else N
        inputs = {"Base Color": base, "Metallic": metallic, "Roughness": roughness, "Specular IOR Level": level,
                  "Anisotropic": anisotropic, "Anisotropic Rotation": rotation}
        if not schlick:
            bsdfs.append(_principled(g, T, shading, {**inputs, "Coat Weight": coat_weight,
                                                     "Coat Roughness": coat_roughness}, coat_normal=N))
            continue
        below = _scaled(g, _principled(g, T, shading, inputs),
                        g.math("SUBTRACT", 1.0, g.math("MULTIPLY", coat_weight, fresnel)))
        bsdfs.append(_add_shader(g, below, _scaled(g, _schlick_lobe(g, T, N, coat_roughness), coat_weight)))
    return bsdfs


def _mix(g: Graph, fac, a, b):
    mix = g.node("ShaderNodeMixShader")
    g.link(fac, mix.inputs[0])
    g.link(a, mix.inputs[1])
    g.link(b, mix.inputs[2])
    return mix.outputs[0]


def _add_shader(g: Graph, a, b):
    n = g.node("ShaderNodeAddShader")
    g.link(a, n.inputs[0])
    g.link(b, n.inputs[1])
    return n.outputs[0]


def build_group(name: str, image, layout: dict, light_slots: list, parts: list | None = None):
    """Create a new node group (and its per-channel groups, unless `parts` from an earlier
    group of the same atlas are given); returns it.

    light_slots: light_rig.LightSlot objects (a position and an intensity Empty per light)."""
    n_blocks = layout["blocks"]
    chunks = [range(b, min(b + BLOCKS_PER_CLOSURE, n_blocks)) for b in range(0, n_blocks, BLOCKS_PER_CLOSURE)]
    layered = bool(layout.get("analytic"))
    if parts is None:
        parts = [[channel_group(f"{name} {'RGB'[ch]}{k + 1}", image, layout, ch, chunk)
                  for k, chunk in enumerate(chunks)] for ch in range(3)]
    if layered and len(parts) < 6:  # the picked parts (a group built before they existed has none)
        parts = parts[:3] + [[channel_group(f"{name} {'RGB'[ch]}{k + 1} picked", image, layout, ch, chunk, picked=True)
                              for k, chunk in enumerate(chunks)] for ch in range(3)]
    tree = _new_tree(name)
    tree["tvbtf_atlas"] = image
    tree["tvbtf_parts"] = {f"{ch}:{k}": part for ch in range(len(parts)) for k, part in enumerate(parts[ch])}
    iface = tree.interface
    s_vec = iface.new_socket("Vector", in_out="INPUT", socket_type="NodeSocketVector")
    s_vec.hide_value = True
    s_vec.description = "Texture coordinates (the material feeds its UV map; 1 x 1 is one sample tile)"
    s_tan = iface.new_socket("Tangent", in_out="INPUT", socket_type="NodeSocketVector")
    s_tan.hide_value = True
    s_tan.description = "Tangent along the texture's u direction (the material feeds its UV map's tangent)"
    ages = layout["ages"]
    s_age = iface.new_socket("Age", in_out="INPUT", socket_type="NodeSocketFloat")
    s_age.default_value = ages[0]
    s_age.min_value, s_age.max_value = min(ages), max(ages)
    s_rate = iface.new_socket("Rate", in_out="INPUT", socket_type="NodeSocketFloat")
    s_rate.default_value = 1.0
    s_rate.min_value, s_rate.max_value = 0.0, 10.0
    s_rate.description = ("Pace of aging: the material shows the age first + (Age - first) x Rate. Link a "
                          "painted mask here to age parts of an object faster or slower")
    s_strength = iface.new_socket("Strength", in_out="INPUT", socket_type="NodeSocketFloat")
    s_strength.default_value = 1.0
    s_strength.min_value = 0.0
    s_detail = iface.new_socket("Detail", in_out="INPUT", socket_type="NodeSocketFloat")
    s_detail.default_value = float(layout["components"])
    s_detail.min_value, s_detail.max_value = 0.0, float(layout["components"])
    s_detail.description = "Components the real-time path uses (up to the number baked at import)"
    s_world = iface.new_socket("World", in_out="INPUT", socket_type="NodeSocketFloat")
    s_world.default_value = 1.0
    s_world.min_value, s_world.max_value = 0.0, 1.0
    s_world.description = ("Diffuse response to the world and indirect light (the package's average albedo); "
                           "the lights the material handles itself are excluded from it by light linking")
    s_warped = iface.new_socket("Warped", in_out="INPUT", socket_type="NodeSocketFloat")
    s_warped.default_value = 1.0 if layout.get("time_warp") else 0.0
    s_warped.min_value, s_warped.max_value = 0.0, 1.0
    s_warped.description = ("Interpolation between measured ages: 0 linear (every texel at the same pace), "
                            "1 warped (each texel changes at its own onset, from the package's time-warp maps)")
    s_sharp = iface.new_socket("Sharpness", in_out="INPUT", socket_type="NodeSocketFloat")
    s_sharp.default_value = 1.0
    s_sharp.min_value, s_sharp.max_value = 0.05, 20.0
    s_sharp.description = "Warped interpolation: how abruptly changing texels change (1: as measured)"
    iface.new_socket("Emission", in_out="OUTPUT", socket_type="NodeSocketShader")
    if layered:
        # the Principled layer alone, for the OSL path, whose Script node renders the residual
        s_layer = iface.new_socket("Layer", in_out="OUTPUT", socket_type="NodeSocketShader")
        s_layer.description = "The analytic layer alone (its Principled BSDFs), without the residual's emission"
        s_dither = iface.new_socket("Dither", in_out="INPUT", socket_type="NodeSocketFloat")
        s_dither.default_value = 1.0
        s_dither.min_value, s_dither.max_value = 0.0, 1.0
        s_dither.description = ("On (above 0.5): each sample shades one of the four texels around it, one of "
                                "the two aging steps and one of the residual's measured directions around the "
                                "view and each light, picked by their weights, so their BSDFs blend (the noise "
                                "goes with samples) at a fraction of the cost. Off: all of them blended, and "
                                "the texels' inputs (smooth at one sample, but e.g. half-way between steel and "
                                "rust a lighter BSDF than either)")
    g = Graph(tree)
    gin = g.node("NodeGroupInput")
    gout = g.node("NodeGroupOutput")
    age, strength, detail = gin.outputs["Age"], gin.outputs["Strength"], gin.outputs["Detail"]
    world, warped, sharpness = gin.outputs["World"], gin.outputs["Warped"], gin.outputs["Sharpness"]

    # frame: shading normal, UV tangent made orthonormal, bitangent; the view direction
    geo = g.node("ShaderNodeNewGeometry")
    N = geo.outputs["Normal"]
    T0 = gin.outputs["Tangent"]
    along = g.dot(T0, N)
    T = g.normalize(g.vmath("SUBTRACT", T0, g.vmath("MULTIPLY", N, g.combine(along, along, along))))
    B = g.vmath("CROSS_PRODUCT", N, T)
    view, cos_view = _to_tangent(g, geo.outputs["Incoming"], T, B, N)
    u, v, _ = g.separate(gin.outputs["Vector"])
    u, v = g.math("FRACT", u), g.math("FRACT", v)

    # the two aging steps around Age and the weight of the later one
    steps = len(ages)
    age = g.math("MULTIPLY_ADD", g.math("SUBTRACT", age, ages[0]), gin.outputs["Rate"], ages[0])
    a = g.math("MINIMUM", g.math("MAXIMUM", age, ages[0]), ages[-1])
    i0 = g.value(0.0)
    for k in range(1, steps - 1):
        i0 = g.math("ADD", i0, g.math("GREATER_THAN", a, ages[k] - 1e-9 * max(1.0, abs(ages[k]))))
    if steps > 1:
        a0 = _select(g, ages[:-1], i0)
        a1 = _select(g, ages[1:], i0)
        t = g.math("DIVIDE", g.math("SUBTRACT", a, a0), g.math("MAXIMUM", g.math("SUBTRACT", a1, a0), 1e-12), clamp=True)
    else:
        t = g.value(0.0)
    t_linear = t
    band = float(layout["band_height"])
    band_y = (g.math("MULTIPLY", i0, band), g.math("MULTIPLY", g.math("MINIMUM", g.math("ADD", i0, 1.0), steps - 1), band))
    if steps > 1:
        ramp = _warp_weight(g, image, layout, u, v, band_y[0], t, warped, sharpness)
        # 1 - (1 - ramp x [t > 0]) x [t < 1] is the ramp, and 0 or 1 exactly at a measured age
        # (so is the ramp); written so because with Age a constant Cycles folds a multiply by
        # a constant 0 and drops the unused step's lookups and BSDF, which it cannot know of
        # the ramp read from the warp maps
        started = g.math("MULTIPLY", ramp, g.math("GREATER_THAN", t, 0.0))
        t = g.math("SUBTRACT", 1.0, g.math("MULTIPLY", g.math("SUBTRACT", 1.0, started), g.math("LESS_THAN", t, 1.0)))
    step_weight = (g.math("SUBTRACT", 1.0, t), t)

    vi, vw = _cell_weights(g, image, layout, "views", view)
    view_cells, view_weights = g.combine(*vi), g.combine(*vw)
    debug = {"view": view, "view_weights": view_weights, "view_cells": view_cells, "normal": N, "tangent": T}

    # world light: a Diffuse BSDF of the texel's average albedo, blended between the two steps;
    # a package with an analytic layer has its Principled BSDFs instead, lit by every light
    # (the rig's too) and the world, and its factors (the residual) stay emissions under the
    # rig, all of them off at Detail 0
    W, H = layout["resolution"]
    ax0, ay0 = layout["albedo"]
    albedo = None
    for k_step in range(0 if layered else 2):
        x = g.math("MULTIPLY_ADD", u, float(W), ax0 + 1.0)
        y = g.math("ADD", g.math("MULTIPLY_ADD", v, float(H), ay0 + 1.0), band_y[k_step])
        col, _ = g.lookup(image, x, y, layout["size"], linear=True)
        scaled = g.vmath("SCALE", col, None)
        g.link(step_weight[k_step], scaled.node.inputs["Scale"])
        albedo = scaled if albedo is None else g.vmath("ADD", albedo, scaled)
    if layered:
        # Dither on: a sample picks one step with its weight (and one texel, _principled_layer),
        # so the steps' Mix Shader factor is 0 or 1 and Cycles runs one step's lookups, BSDFs
        # and residual (its SVM jumps over a mix branch of weight 0); the mean is the mix
        noise = g.node("ShaderNodeTexWhiteNoise", noise_dimensions="3D")
        g.link(geo.outputs["Position"], noise.inputs["Vector"])
        r_u, r_v, r_t = g.separate(noise.outputs["Color"])
        on = g.math("GREATER_THAN", gin.outputs["Dither"], 0.5)
        # and one view and one light direction of the residual's 3 x 3 interpolation, with their
        # barycentric weights (another hash of the position: independent of the picks above)
        noise_ang = g.node("ShaderNodeTexWhiteNoise", noise_dimensions="4D")
        g.link(geo.outputs["Position"], noise_ang.inputs["Vector"])
        noise_ang.inputs["W"].default_value = 1.0
        r_view, r_light, _ = g.separate(noise_ang.outputs["Color"])
        view_pick = _vertex_pick(g, vi, vw, r_view)
        step_fac = _either(g, on, t, _step_pick(g, t, r_t, t_linear))
        step_shaders = _principled_layer(g, image, layout, u, v, band_y, T, N, cos_view, r_u, r_v, on)
        total = _mix(g, step_fac, *step_shaders)
        # the Layer output (the OSL path's) mixes the steps by their weight: OSL evaluates both
        # branches of a mix anyway, and with the step picked there one render in two had a
        # block of pixels 1e3-1e4 x too bright (the OSL band of docs/blender.md; not with this)
        g.link(_mix(g, t, *step_shaders), gout.inputs["Layer"])
        residual_on = g.math("MINIMUM", g.math("MAXIMUM", detail, 0.0), 1.0)
    else:
        diffuse_scale = g.vmath("SCALE", albedo, None)
        g.link(g.math("MULTIPLY", world, strength), diffuse_scale.node.inputs["Scale"])
        diffuse = g.node("ShaderNodeBsdfDiffuse")
        g.link(diffuse_scale, diffuse.inputs["Color"])
        g.link(N, diffuse.inputs["Normal"])
        total = diffuse.outputs[0]  # shader socket: the diffuse term plus the lights' emissions
        residual_on = 1.0
    for slot in light_slots:
        pos = g.node("ShaderNodeTexCoord", object=slot.position).outputs["Object"]
        inten_local = g.node("ShaderNodeTexCoord", object=slot.intensity).outputs["Object"]
        # the intensity Empty sits at (r, g, b) * I in world space: recover that from P - local
        intensity = g.vmath("SUBTRACT", geo.outputs["Position"], inten_local)
        to_light = g.vmath("MULTIPLY", pos, (-1.0, -1.0, -1.0))  # the Empty sits at the light
        dist2 = g.math("MAXIMUM", g.dot(to_light, to_light), 1e-12)
        light, _ = _to_tangent(g, g.normalize(to_light), T, B, N)
        lit = g.math("GREATER_THAN", g.dot(to_light, N), 0.0)  # no light from below the surface
        li, lw = _cell_weights(g, image, layout, "lights", light)
        light_cells, light_weights = g.combine(*li), g.combine(*lw)
        if layered:
            light_pick = _vertex_pick(g, li, lw, r_light)
        debug.setdefault("light", light)
        debug.setdefault("light_weights", light_weights)
        # radiance = value * E / pi with E = I / d^2 per colour channel, zero from below
        irradiance = g.vmath("DIVIDE", intensity, g.combine(dist2, dist2, dist2))
        scaled = g.vmath("SCALE", irradiance, None)
        g.link(g.math("MULTIPLY", g.math("MULTIPLY", lit, residual_on), 1.0 / math.pi), scaled.node.inputs["Scale"])
        e_rgb = g.separate(scaled)
        debug.setdefault("irradiance", irradiance)
        for ch in range(3):
            # layered: each step's emissions of this light and channel summed, the two sums mixed
            # by the steps' factor; a mix per light and channel, because the nodes both of its
            # branches use stay on the SVM stack through both (a mix of two sums over every
            # light held them all at once and overflowed it at 8 components and 4 lights: black)
            step_sums = [None, None]
            for k_step, k_part in ((k, p) for k in range(2) for p in range(len(parts[ch]))):
                values = []
                # layered: with Dither on each sample reads the residual at its picked view and
                # light vertices (one lookup per block for nine; the same mean); with Dither a
                # constant Cycles folds the choice and drops the other part's lookups
                for part, cells in ((parts[ch][k_part], (view_cells, light_cells)),
                                    *(((parts[3 + ch][k_part], (view_pick, light_pick)),) if layered else ())):
                    node = g.node("ShaderNodeGroup", node_tree=part)
                    for sock, src in (("View Cells", cells[0]), ("View Weights", view_weights),
                                      ("Light Cells", cells[1]), ("Light Weights", light_weights),
                                      ("U", u), ("V", v), ("Band Y", band_y[k_step]), ("Detail", detail)):
                        g.link(src, node.inputs[sock])
                    values.append(node.outputs["Value"])
                value = _either(g, on, *values) if layered else values[0]
                debug.setdefault(f"value{ch}{k_step}", g.combine(value, value, value))
                # layered: the step's own sum, weighted by the steps' mix
                weighted = value if layered else g.math("MULTIPLY", value, step_weight[k_step])
                rgb = [0.0, 0.0, 0.0]
                rgb[ch] = g.math("MULTIPLY", weighted, e_rgb[ch])
                emission = g.node("ShaderNodeEmission")
                g.link(g.combine(*rgb), emission.inputs["Color"])
                g.link(strength, emission.inputs["Strength"])
                if layered:
                    step_sums[k_step] = (emission.outputs[0] if step_sums[k_step] is None
                                         else _add_shader(g, step_sums[k_step], emission.outputs[0]))
                else:
                    total = _add_shader(g, total, emission.outputs[0])
            if layered:
                total = _add_shader(g, total, _mix(g, step_fac, *step_sums))
    probe = os.environ.get("TVBTF_NODE_PROBE")  # development aid: show an intermediate value
    if probe in debug:
        emission = g.node("ShaderNodeEmission")
        g.link(debug[probe], emission.inputs["Color"])
        total = emission.outputs[0]
    g.link(total, gout.inputs["Emission"])
    # texture lookups the graph holds per shading point: this tree's own (the view's and each
    # light's cell weights among them) plus the channel parts instanced per light and step (on a
    # layered package a sample with Dither on runs far fewer: one step, and the picked parts)
    per_light = 2 * sum(p["tvbtf_lookups"] for ps in parts for p in ps)
    tree["tvbtf_lookups"] = g.lookups + per_light * len(light_slots)
    tree["tvbtf_lights"] = len(light_slots)
    return tree
