// The tabulated basis s(x)·H_c(x)(w_i, w_r) between measured directions,
// as btfkit.viewer.residual computes it on the CPU: each direction set is
// triangulated in the Lambert azimuthal equal-area projection
// q = xy * sqrt(2 / (1 + z)); a cell table (residual.direction_cells)
// gives the containing triangle at once where its cell lies inside one,
// else the lookup grid's starting triangle for a short walk, and H is
// interpolated bilinearly over the (light triangle) x (view triangle)
// vertex pairs.  The view's weights are found once per fragment
// (view_weights), the light's per light.  It is the
// residual of a Lafortune fit, the basis of a hybrid and the whole BTF of
// a factorized or local fit, always in its RGB form (per-channel
// coefficients on the concatenated bases, BasisTerm.rgb_form).
//
// *_triangles (residual.triangle_table), triangle t: texel (2t, 0) the
// barycentric transform T row-major, (2t + 1, 0) its origin r and the
// vertices' direction indices (i_0 + VIEWER_TABLE_DIRECTIONS i_1, i_2),
// (2t, 1) the neighbour opposite each vertex (-1 on the hull): a direction
// inside a cell reads two texels of its triangle, the walk also row 1.
// residual_basis layer c * residual_groups + g, texel (light, view):
// H_{c, 4g..4g+3}[view][light] of cluster c (c = 0 without clusters).

uniform sampler2D light_cells;  // residual.direction_cells: t >= 0 inside triangle t, -1 - start elsewhere
uniform sampler2D light_triangles;
uniform sampler2D view_cells;
uniform sampler2D view_triangles;
uniform sampler2DArray residual_basis;
// ceil(rank / 4), 0 without a basis, and the layers of residual_maps in
// use (3 groups): compile-time constants of the program (material_program
// compiles one per material), so that every index into a Texel's
// coefficient array is a constant and the arrays stay in registers
const int residual_groups = VIEWER_MAX_RESIDUAL_GROUPS;
const int residual_layers = VIEWER_RESIDUAL_LAYERS;
uniform int residual_clusters;  // bases in residual_basis (1: one for all texels)

vec2 equal_area(vec3 w)
{
    return w.xy * sqrt(2.0 / (1.0 + max(w.z, 0.0)));
}

// Row 0 of triangle t's two texels (residual.triangle_table): T row-major,
// and (r, packed vertex indices).
struct Triangle {
    vec4 m;
    vec4 o;
};

Triangle triangle_at(sampler2D triangles, int t)
{
    Triangle tri;
    tri.m = texelFetch(triangles, ivec2(2 * t, 0), 0);
    tri.o = texelFetch(triangles, ivec2(2 * t + 1, 0), 0);
    return tri;
}

vec3 barycentric(Triangle tri, vec2 q)
{
    vec2 d = q - tri.o.xy;
    vec2 b = vec2(tri.m.x * d.x + tri.m.y * d.y, tri.m.z * d.x + tri.m.w * d.y);
    return vec3(b, 1.0 - b.x - b.y);
}

// Direction indices and weights of direction w in one triangulated set.
struct DirectionWeights {
    ivec3 index;
    vec3 weight;
};

DirectionWeights interpolation_weights(sampler2D cells, sampler2D triangles, vec3 w)
{
    vec2 q = equal_area(w);
    int size = textureSize(cells, 0).x;
    ivec2 cell = ivec2(floor((q * VIEWER_INV_SQRT2 + 1.0) * float(size) / 2.0));
    cell = clamp(cell, ivec2(0), ivec2(size - 1));
    float entry = texelFetch(cells, cell, 0).r;
    int t = int(entry >= 0.0 ? entry : -1.0 - entry);
    Triangle tri = triangle_at(triangles, t);
    for (int step = 0; step < VIEWER_WALK_STEPS; ++step) {
        if (entry >= 0.0) {
            break;  // the cell lies inside triangle t
        }
        vec3 b = barycentric(tri, q);
        float low = min(b.x, min(b.y, b.z));
        // the CPU's argmin: first of equal minima
        int j = b.x == low ? 0 : (b.y == low ? 1 : 2);
        int next = int(texelFetch(triangles, ivec2(2 * t, 1), 0)[j]);
        if (!(low < -VIEWER_WALK_TOLERANCE) || next < 0) {
            break;
        }
        t = next;
        tri = triangle_at(triangles, t);
    }
    vec3 b = max(barycentric(tri, q), vec3(0.0));
    DirectionWeights out_w;
    out_w.weight = b / (b.x + b.y + b.z);
    int pair = int(tri.o.z);
    out_w.index = ivec3(pair % VIEWER_TABLE_DIRECTIONS, pair / VIEWER_TABLE_DIRECTIONS, int(tri.o.w));
    return out_w;
}

DirectionWeights view_weights(vec3 wr)
{
    return interpolation_weights(view_cells, view_triangles, wr);
}

// The interpolation weights of one (light, view) pair, shared by every
// cluster's basis.
struct BasisWeights {
    ivec3 li;
    vec3 lw;
    ivec3 vi;
    vec3 vw;
};

BasisWeights pair_weights(vec3 wi, DirectionWeights view)
{
    DirectionWeights light = interpolation_weights(light_cells, light_triangles, wi);
    BasisWeights w;
    w.li = light.index;
    w.lw = light.weight;
    w.vi = view.index;
    w.vw = view.weight;
    return w;
}

BasisWeights basis_weights(vec3 wi, vec3 wr)
{
    return pair_weights(wi, view_weights(wr));
}

// sum_b wv_b * H[view_b][light] of layer `layer`, four basis functions at once.
vec4 basis_row(int layer, int light, ivec3 views, vec3 wv)
{
    return wv.x * texelFetch(residual_basis, ivec3(light, views.x, layer), 0)
         + wv.y * texelFetch(residual_basis, ivec3(light, views.y, layer), 0)
         + wv.z * texelFetch(residual_basis, ivec3(light, views.z, layer), 0);
}

// H_{4g..4g+3} of cluster c's basis at the weights' directions.
vec4 basis_functions(int cluster, int g, BasisWeights w)
{
    int layer = cluster * residual_groups + g;
    return w.lw.x * basis_row(layer, w.li.x, w.vi, w.vw)
         + w.lw.y * basis_row(layer, w.li.y, w.vi, w.vw)
         + w.lw.z * basis_row(layer, w.li.z, w.vi, w.vw);
}

// s on cluster c's basis; s: per group g, layers g (R), groups + g (G),
// 2 groups + g (B).
vec3 basis_sum(vec4 s[VIEWER_MAX_RESIDUAL_LAYERS], int cluster, BasisWeights w)
{
    vec3 total = vec3(0.0);
    for (int g = 0; g < VIEWER_MAX_RESIDUAL_GROUPS; ++g) {
        vec4 h = basis_functions(cluster, g, w);
        total += vec3(dot(s[g], h), dot(s[residual_groups + g], h),
                      dot(s[2 * residual_groups + g], h));
    }
    return total;
}

vec3 residual_value(vec4 s[VIEWER_MAX_RESIDUAL_LAYERS], int cluster, vec3 wi, vec3 wr)
{
    if (residual_groups == 0) {
        return vec3(0.0);
    }
    return basis_sum(s, cluster, basis_weights(wi, wr));
}
