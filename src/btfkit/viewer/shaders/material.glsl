#include "lafortune.glsl"
#include "residual.glsl"
// One fitted material: float16 parameter maps (lobes and basis coefficients
// in array textures) and its cube value for given sample-frame directions,
//
//   cube = a * f_r + h * s.H,   a = cos_included ? max(0, w_i.z) : 1,
//   h = cos_included ? (w_i.z > 0) : 1
//
// (docs/fitting.md): the basis term is in the cube's units and, like the
// measurement, no light arrives from below the horizon.  A factorized or
// local fit has no lobes and zero rho maps: f_r = 0 exactly and the value
// is the basis term alone.
//
// Guided fits (VIEWER_GUIDED): the basis is a factorization of the data and
// the texel's lobes g = a * f_r guide its interpolation,
//
//   cube = g(w_i, w_r) + h * sum_a sum_b w_a w_b [s.H[v_b][l_a] - g(L_a, V_b)],
//
// the same 3 x 3 (light vertex, view vertex) pairs and weights as H; L_a,
// V_b the table directions (table_directions).  At a table pair it is the
// table entry; cos_included and w_i.z <= 0 give 0 (g is 0 there too).
//
// Clusters (local fits): residual_cluster holds each texel's cluster, an
// integer texture read with texelFetch only (ids are never interpolated).
// Filtering coefficients across a cluster border would weigh one
// cluster's coefficients with another's basis, so a clustered material is
// filtered by blending *values*: the shader computes the sampler's own
// footprint (filter_taps on the CPU) and reads the taps' clusters.  When
// they agree (inside a cluster) the sampler filters the coefficients as
// for one basis; across a border the taps sharing a cluster are blended
// by hand (exact, the value is linear in s) and each distinct cluster of
// the footprint is evaluated once (basis_value), two to four evaluations.
// VIEWER_CLUSTERED (0 for one basis) leaves that code out of the program.
//
// Lobes across a material boundary: rho_d and rho_s enter the value
// linearly, C and n do not, and interpolating an exponent of 2 with one of
// 300 (or a lobe with none) makes a lobe brighter and wider than either
// side's: a fringe.  lobe_blend (render.lobe_blend_map, computed on the
// CPU) marks the footprints whose first tap needs the taps' lobe *values*
// blended; there the shader evaluates each tap's lobes and weighs them
// (taps = 4), elsewhere it interpolates the parameters (taps = 1).
// VIEWER_BLEND (0 when the map marks nothing) leaves that code out.

uniform sampler2D rho_d_map;
uniform sampler2D rho_s_map;
uniform sampler2DArray lobe_maps;      // layer j: (C_x, C_y, C_z, n) of lobe j
uniform sampler2DArray residual_maps;  // s, see residual_value
uniform sampler2D lobe_blend;          // 1: blend the lobe values of the footprint starting here
#if VIEWER_GUIDED
uniform sampler2D table_directions;    // texel (d, 0): light direction d; (d, 1): view direction d
#endif
#if VIEWER_CLUSTERED
uniform isampler2D residual_cluster;   // cluster per texel (r), nearest
#endif
// the material's lobe count, a compile-time constant of its program (so
// that a material without lobes carries no lobe code: llvmpipe runs both
// sides of a branch)
const int n_lobes = VIEWER_LOBES;
uniform bool cos_included;
uniform bool material_linear;  // the material's samplers filter linearly
uniform bool material_repeat;  // ... and repeat (else clamp to the edge)

struct Texel {
    vec3 rho_d;
    // the lobes: rho_s and (C_x, C_y, C_z, n) per lobe, filtered (taps = 1),
    // or the first tap's own, rho_s times its weight, with the other three
    // taps read in texel_brdf (taps = 4: values blended)
    int taps;
    vec3 rho_s;
    vec4 lobes[VIEWER_LOBE_ARRAY];
#if VIEWER_BLEND
    // taps 1-3 of a blended footprint: their rho_s and lobes (tap a, lobe
    // j at (a - 1) * VIEWER_LOBE_ARRAY + j), read once per fragment
    vec3 tap_rho_s[VIEWER_TAPS - 1];
    vec4 tap_lobes[(VIEWER_TAPS - 1) * VIEWER_LOBE_ARRAY];
#endif
    vec4 s[VIEWER_MAX_RESIDUAL_LAYERS];  // coefficients on cluster `cluster`'s basis
    int cluster;
    // the filter footprint: taps' texels, weights and clusters; taps whose
    // cluster differs from `cluster` are not in s (see basis_value)
    ivec4 tap_col;
    ivec4 tap_row;
    vec4 tap_weight;
    ivec4 tap_cluster;
};

// The texels and weights a sampler of the material reads at uv (GL's
// LINEAR or NEAREST footprint, REPEAT or CLAMP_TO_EDGE).
void footprint(vec2 uv, out ivec4 col, out ivec4 row, out vec4 weight)
{
    ivec2 size = textureSize(rho_d_map, 0);
    vec2 st = material_repeat ? fract(uv) : uv;
    if (material_linear) {
        vec2 p = st * vec2(size) - VIEWER_TEXEL_CENTRE;
        vec2 f = floor(p);
        vec2 a = p - f;
        ivec2 i = ivec2(f);
        col = ivec4(i.x, i.x + 1, i.x, i.x + 1);
        row = ivec4(i.y, i.y, i.y + 1, i.y + 1);
        weight = vec4((1.0 - a.x) * (1.0 - a.y), a.x * (1.0 - a.y), (1.0 - a.x) * a.y, a.x * a.y);
    } else {
        ivec2 i = ivec2(floor(st * vec2(size)));
        col = ivec4(i.x);
        row = ivec4(i.y);
        weight = vec4(1.0, 0.0, 0.0, 0.0);
    }
    if (material_repeat) {
        col += size.x * (ivec4(lessThan(col, ivec4(0))) - ivec4(greaterThanEqual(col, ivec4(size.x))));
        row += size.y * (ivec4(lessThan(row, ivec4(0))) - ivec4(greaterThanEqual(row, ivec4(size.y))));
    } else {
        col = clamp(col, ivec4(0), ivec4(size.x - 1));
        row = clamp(row, ivec4(0), ivec4(size.y - 1));
    }
}

#if VIEWER_CLUSTERED

// s = sum of the footprint's taps on cluster c, weighted.
void cluster_coefficients(Texel t, int c, out vec4 s[VIEWER_MAX_RESIDUAL_LAYERS])
{
    vec4 w = t.tap_weight * vec4(equal(t.tap_cluster, ivec4(c)));
    ivec2 t0 = ivec2(t.tap_col.x, t.tap_row.x), t1 = ivec2(t.tap_col.y, t.tap_row.y);
    ivec2 t2 = ivec2(t.tap_col.z, t.tap_row.z), t3 = ivec2(t.tap_col.w, t.tap_row.w);
    for (int i = 0; i < VIEWER_MAX_RESIDUAL_LAYERS; ++i) {
        s[i] = i < residual_layers
            ? w.x * texelFetch(residual_maps, ivec3(t0, i), 0) + w.y * texelFetch(residual_maps, ivec3(t1, i), 0)
              + w.z * texelFetch(residual_maps, ivec3(t2, i), 0) + w.w * texelFetch(residual_maps, ivec3(t3, i), 0)
            : vec4(0.0);
    }
}
#endif

// Filtered parameters at texture coordinate uv (the sampler's filter).
Texel texel_at_uv(vec2 uv)
{
    Texel t;
    t.rho_d = texture(rho_d_map, uv).rgb;
    t.cluster = 0;
    t.tap_col = t.tap_row = t.tap_cluster = ivec4(0);
    t.tap_weight = vec4(0.0);
    bool blend = false;
    if (material_linear && (VIEWER_BLEND != 0 || residual_clusters > 1)) {
        footprint(uv, t.tap_col, t.tap_row, t.tap_weight);
#if VIEWER_BLEND
        blend = texelFetch(lobe_blend, ivec2(t.tap_col.x, t.tap_row.x), 0).r != 0.0;
#endif
    }
    t.taps = blend ? VIEWER_TAPS : 1;
#if VIEWER_BLEND
    for (int a = 0; a < VIEWER_TAPS - 1; ++a) {
        t.tap_rho_s[a] = vec3(0.0);
    }
    for (int j = 0; j < (VIEWER_TAPS - 1) * VIEWER_LOBE_ARRAY; ++j) {
        t.tap_lobes[j] = vec4(0.0);
    }
#endif
#if VIEWER_BLEND && VIEWER_END_TESTED_LOOPS
    t.rho_s = texture(rho_s_map, uv).rgb;
    for (int j = 0; j < VIEWER_LOBE_ARRAY; ++j) {
        // layers past n_lobes may not exist; texel_brdf never reads them
        t.lobes[j] = j < n_lobes ? texture(lobe_maps, vec3(uv, float(j))) : vec4(0.0);
    }
    // where the lobes blend, the footprint's own texels in place of the
    // filtered ones: tap a in pass a (llvmpipe runs the first pass of a
    // loop always, masked, but later ones only for a group of fragments
    // that needs them, so elsewhere this costs one tap's fetches).  Every
    // index into the texel's arrays is a constant.
    for (int a = 0; a < (blend ? VIEWER_TAPS : 0); ++a) {
        ivec2 texel = ivec2(t.tap_col.x, t.tap_row.x);
        for (int b = 1; b < VIEWER_TAPS; ++b) {
            texel = a == b ? ivec2(t.tap_col[b], t.tap_row[b]) : texel;
        }
        vec3 rho_s = texelFetch(rho_s_map, texel, 0).rgb;
        for (int j = 0; j < VIEWER_LOBE_ARRAY; ++j) {
            vec4 lobe = j < n_lobes ? texelFetch(lobe_maps, ivec3(texel, j), 0) : vec4(0.0);
            t.lobes[j] = a == 0 ? lobe : t.lobes[j];
            for (int b = 1; b < VIEWER_TAPS; ++b) {
                int k = (b - 1) * VIEWER_LOBE_ARRAY + j;
                t.tap_lobes[k] = a == b ? lobe : t.tap_lobes[k];
            }
        }
        t.rho_s = a == 0 ? t.tap_weight.x * rho_s : t.rho_s;
        for (int b = 1; b < VIEWER_TAPS; ++b) {
            t.tap_rho_s[b - 1] = a == b ? rho_s : t.tap_rho_s[b - 1];
        }
    }
#else
#if VIEWER_BLEND
    // taps 1-3 once where the lobes blend (a loop rather than an if: a
    // GPU or SwiftShader skips it where no fragment of a group enters)
    for (int once = 0; once < t.taps + 1 - VIEWER_TAPS; ++once) {
        for (int a = 1; a < VIEWER_TAPS; ++a) {
            ivec2 texel = ivec2(t.tap_col[a], t.tap_row[a]);
            t.tap_rho_s[a - 1] = texelFetch(rho_s_map, texel, 0).rgb;
            for (int j = 0; j < n_lobes; ++j) {
                t.tap_lobes[(a - 1) * VIEWER_LOBE_ARRAY + j] = texelFetch(lobe_maps, ivec3(texel, j), 0);
            }
        }
    }
#endif
    if (blend) {
        ivec2 first = ivec2(t.tap_col.x, t.tap_row.x);
        t.rho_s = t.tap_weight.x * texelFetch(rho_s_map, first, 0).rgb;
        for (int j = 0; j < VIEWER_LOBE_ARRAY; ++j) {
            t.lobes[j] = j < n_lobes ? texelFetch(lobe_maps, ivec3(first, j), 0) : vec4(0.0);
        }
    } else {
        t.rho_s = texture(rho_s_map, uv).rgb;
        for (int j = 0; j < VIEWER_LOBE_ARRAY; ++j) {
            // layers past n_lobes may not exist; texel_brdf never reads them
            t.lobes[j] = j < n_lobes ? texture(lobe_maps, vec3(uv, float(j))) : vec4(0.0);
        }
    }
#endif
#if VIEWER_CLUSTERED
    if (residual_clusters > 1) {
        if (!material_linear) {
            footprint(uv, t.tap_col, t.tap_row, t.tap_weight);
        }
        int nearest = 0;
        for (int a = 0; a < 4; ++a) {
            t.tap_cluster[a] = texelFetch(residual_cluster, ivec2(t.tap_col[a], t.tap_row[a]), 0).r;
            if (t.tap_weight[a] > t.tap_weight[nearest]) {
                nearest = a;
            }
        }
        t.cluster = t.tap_cluster[nearest];
        if (any(notEqual(t.tap_cluster, ivec4(t.cluster)))) {
            // across a border: the taps of the nearest texel's cluster here,
            // the others in basis_value
            cluster_coefficients(t, t.cluster, t.s);
            return t;
        }
    }
#endif
    // one basis for the whole footprint: filtering the coefficients is
    // filtering the values, and the sampler does it
    for (int i = 0; i < VIEWER_MAX_RESIDUAL_LAYERS; ++i) {
        t.s[i] = i < residual_layers
            ? texture(residual_maps, vec3(uv, float(i))) : vec4(0.0);
    }
    return t;
}

// One texel's own parameters, unfiltered.
Texel texel_at(ivec2 texel)
{
    Texel t;
    t.rho_d = texelFetch(rho_d_map, texel, 0).rgb;
    t.taps = 1;
    t.rho_s = texelFetch(rho_s_map, texel, 0).rgb;
    for (int j = 0; j < VIEWER_LOBE_ARRAY; ++j) {
        t.lobes[j] = j < n_lobes ? texelFetch(lobe_maps, ivec3(texel, j), 0) : vec4(0.0);
    }
    for (int i = 0; i < VIEWER_MAX_RESIDUAL_LAYERS; ++i) {
        t.s[i] = i < residual_layers
            ? texelFetch(residual_maps, ivec3(texel, i), 0) : vec4(0.0);
    }
#if VIEWER_CLUSTERED
    t.cluster = residual_clusters > 1 ? texelFetch(residual_cluster, texel, 0).r : 0;
#else
    t.cluster = 0;
#endif
    t.tap_col = ivec4(texel.x);
    t.tap_row = ivec4(texel.y);
    t.tap_weight = vec4(1.0, 0.0, 0.0, 0.0);
    t.tap_cluster = ivec4(t.cluster);
    return t;
}

// f_r of the texel: rho_d + sum over its taps of rho_s * sum_j lobe_j, the
// lobes summed in order j = 0, 1, ... as on the CPU (laf_brdf).  Taps 1-3
// of a blended footprint were read with the texel (once per fragment, not
// per light); their lobes are evaluated here, in code that only groups of
// fragments with a blended footprint run: llvmpipe masks an if rather than
// branching, but leaves a loop once every fragment of the group has left
// it (VIEWER_END_TESTED_LOOPS, see render.viewer_defines).
vec3 texel_brdf(Texel t, vec3 wi, vec3 wr)
{
#if VIEWER_BLEND && VIEWER_END_TESTED_LOOPS
    // tap a in pass a, the test at the end: llvmpipe runs passes 1-3 only
    // for a group of fragments with a blended footprint, and a test at the
    // start would cost a masked pass 1 everywhere (render.viewer_defines).
    // Tap a's lobes and rho_s are picked with constant array indices only.
    vec3 f_r = t.rho_d;
    int a = 0;
    do {
        float lobe_sum = 0.0;
        for (int j = 0; j < n_lobes; ++j) {
            vec4 lobe = t.lobes[j];
            for (int b = 1; b < VIEWER_TAPS; ++b) {
                lobe = a == b ? t.tap_lobes[(b - 1) * VIEWER_LOBE_ARRAY + j] : lobe;
            }
            lobe_sum += laf_lobe(lobe, wi, wr);
        }
        vec3 rho_s = t.rho_s;  // tap 0's, already weighted
        for (int b = 1; b < VIEWER_TAPS; ++b) {
            rho_s = a == b ? t.tap_weight[b] * t.tap_rho_s[b - 1] : rho_s;
        }
        f_r += rho_s * lobe_sum;
    } while (++a < t.taps);
    return f_r;
#else
    float lobe_sum = 0.0;
    for (int j = 0; j < n_lobes; ++j) {
        lobe_sum += laf_lobe(t.lobes[j], wi, wr);
    }
    vec3 f_r = t.rho_d + t.rho_s * lobe_sum;
#if VIEWER_BLEND
    // taps 1-3 in one pass, entered only where the footprint blends
    for (int once = 0; once < t.taps + 1 - VIEWER_TAPS; ++once) {
        for (int a = 1; a < VIEWER_TAPS; ++a) {
            float tap_sum = 0.0;
            for (int j = 0; j < n_lobes; ++j) {
                tap_sum += laf_lobe(t.tap_lobes[(a - 1) * VIEWER_LOBE_ARRAY + j], wi, wr);
            }
            f_r += t.tap_weight[a] * t.tap_rho_s[a - 1] * tap_sum;
        }
    }
#endif
    return f_r;
#endif
}

// s.H of the texel at the weights' directions: its own coefficients on its
// cluster's basis, then, next to a cluster border, the footprint's taps on
// each other cluster, every distinct cluster evaluated once.
vec3 basis_value(Texel t, BasisWeights w)
{
    vec3 total = basis_sum(t.s, t.cluster, w);
#if VIEWER_CLUSTERED
    int c = t.cluster;
    // taps already counted: those on cluster c, and those of weight 0
    ivec4 done = ivec4(equal(t.tap_cluster, ivec4(c))) | ivec4(equal(t.tap_weight, vec4(0.0)));
    for (int pass = 1; pass < 4; ++pass) {
        if (all(bvec4(done))) {
            break;
        }
        // the next cluster in the footprint not evaluated yet
        bool found = false;
        for (int a = 0; a < 4; ++a) {
            if (!found && done[a] == 0) {
                c = t.tap_cluster[a];
                found = true;
            }
        }
        done |= ivec4(equal(t.tap_cluster, ivec4(c)));
        for (int g = 0; g < VIEWER_MAX_RESIDUAL_GROUPS; ++g) {
            vec4 h = basis_functions(c, g, w);
            for (int a = 0; a < 4; ++a) {
                if (t.tap_cluster[a] != c || t.tap_weight[a] == 0.0) {
                    continue;
                }
                ivec2 texel = ivec2(t.tap_col[a], t.tap_row[a]);
                vec3 tap = vec3(dot(texelFetch(residual_maps, ivec3(texel, g), 0), h),
                                dot(texelFetch(residual_maps, ivec3(texel, residual_groups + g), 0), h),
                                dot(texelFetch(residual_maps, ivec3(texel, 2 * residual_groups + g), 0), h));
                total += t.tap_weight[a] * tap;
            }
        }
    }
#endif
    return total;
}

#if VIEWER_GUIDED
// w * g(l, V_view) of one table pair; a pair of weight 0 is skipped (at a
// table direction one light and one view vertex remain).
vec3 guide_pair(Texel t, vec3 l, int view, float weight)
{
    if (weight == 0.0) {
        return vec3(0.0);
    }
    vec3 v = texelFetch(table_directions, ivec2(view, 1), 0).xyz;
    return weight * laf_btf(texel_brdf(t, l, v), l, cos_included);
}

// w_l * sum_b w_b g(L_light, V_b), the view vertices of the weights.
vec3 guide_row(Texel t, BasisWeights w, int light, float weight)
{
    if (weight == 0.0) {
        return vec3(0.0);
    }
    vec3 l = texelFetch(table_directions, ivec2(light, 0), 0).xyz;
    return weight * (guide_pair(t, l, w.vi.x, w.vw.x) + guide_pair(t, l, w.vi.y, w.vw.y)
                     + guide_pair(t, l, w.vi.z, w.vw.z));
}

// sum_a sum_b w_a w_b g(L_a, V_b): the texel's lobes at the 9 table pairs
// the basis is interpolated over, weighted alike.
vec3 guide_at_table(Texel t, BasisWeights w)
{
    return guide_row(t, w, w.li.x, w.lw.x) + guide_row(t, w, w.li.y, w.lw.y) + guide_row(t, w, w.li.z, w.lw.z);
}
#endif

// The view direction's interpolation weights, found once per fragment
// for every light (only a basis uses them).
DirectionWeights material_view(vec3 wr)
{
    DirectionWeights view;
    view.index = ivec3(0);
    view.weight = vec3(0.0);
    if (residual_groups > 0) {
        view = view_weights(wr);
    }
    return view;
}

// The cube's value (see above) for directions in the sample frame, the
// view's weights from material_view(wr).
vec3 material_value_at(Texel t, vec3 wi, vec3 wr, DirectionWeights view)
{
    vec3 f_r = texel_brdf(t, wi, wr);
    vec3 value = laf_btf(f_r, wi, cos_included);
    if (residual_groups > 0 && (!cos_included || wi.z > 0.0)) {
        BasisWeights w = pair_weights(wi, view);
        value += basis_value(t, w);
#if VIEWER_GUIDED
        value -= guide_at_table(t, w);
#endif
    }
    return value;
}

vec3 material_value(Texel t, vec3 wi, vec3 wr)
{
    return material_value_at(t, wi, wr, material_view(wr));
}

// What a renderer adds per light: the irradiance-normalised radiance,
// i.e. the cube value with max(0, cos theta_i) applied once.
vec3 material_radiance(Texel t, vec3 wi, vec3 wr, DirectionWeights view)
{
    vec3 value = material_value_at(t, wi, wr, view);
    return cos_included ? value : value * max(wi.z, 0.0);
}
